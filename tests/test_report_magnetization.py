"""`ferro-art report magnetization --quick`: the files, the CSV's columns, and the physics the
report claims (paper Fig. 4 and the every-k trade-off) checked on the numbers it wrote."""
import argparse
import csv
import math

import pytest

from ferro_art.report import magnetization as rep


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("magnetization")
    parser = argparse.ArgumentParser()
    parser.add_argument("--arch", default="cpu")
    rep.add_arguments(parser)
    args = parser.parse_args(["presets/test_small.toml", "--out", str(out), "--quick", "--arch", "cpu"])
    assert rep.run(args) == 0
    with open(out / "magnetization.csv") as f:
        rows = list(csv.DictReader(f))
    return out, rows


def _final(rows, chi, method):
    """Last CSV row (the last iterate) of one convergence history, and the history."""
    h = [r for r in rows if r["study"] == "convergence" and float(r["chi"]) == chi and r["method"] == method]
    assert h, (chi, method)
    return h[-1], h


def test_files_and_columns(report):
    out, rows = report
    for name in ("magnetization.csv", "magnetization.png", "magnetization.md"):
        assert (out / name).stat().st_size > 0
    assert (out / "magnetization.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "magnetization.png").stat().st_size < 300_000
    assert tuple(rows[0].keys()) == rep.CSV_COLUMNS
    assert {r["study"] for r in rows} == {"convergence", "every", "tol"}
    methods = {r["method"] for r in rows if r["study"] == "convergence"}
    assert methods == {m for m, _ in rep.METHODS}
    md = (out / "magnetization.md").read_text()
    assert "ferro-art report magnetization presets/test_small.toml" in md  # the regenerating command
    assert "- for accuracy: **k = " in md and "- for the picture: **k = " in md


@pytest.mark.parametrize("chi", [1.0, 0.01])  # the test preset's chi (schema default 1) and the paper's
def test_fig4_krylov_converges_neighbours_stall(report, chi):
    _, rows = report
    kr, _ = _final(rows, chi, "krylov")
    nb, _ = _final(rows, chi, "neighbours_fixed_point")
    # reference: dense direct solve at this N (float64); Krylov on the float32 product stops at
    # residual 1e-6: its error is ~1e-6, 1e-3 leaves room for the float32 floor at any chi
    assert float(kr["rmse"]) < 1e-3
    # the truncated (2-spacing) sum converges to another field: "error 2" of Fig. 4 (measured
    # 0.13 at chi = 1, 2e-3 at chi = 0.01); 10x Krylov's error is the claim
    assert float(nb["rmse"]) > 10 * max(float(kr["rmse"]), 1e-7)


def test_fixed_point_converges_small_chi_diverges_large(report):
    _, rows = report
    fp, _ = _final(rows, 0.01, "fixed_point")
    assert float(fp["rmse"]) < 1e-3  # spectral radius ~ 2 chi / 3 << 1
    # chi = 5 on a flat layer: the normal mode's iteration factor 2 chi / (3 + chi) = 1.25 > 1,
    # so the error grows after the first few iterations while Krylov converges
    _, h = _final(rows, rep.CHI_DIVERGE, "fixed_point")
    errs = [float(r["rmse"]) for r in h]
    assert errs[-1] > 2 * min(errs)
    kr, _ = _final(rows, rep.CHI_DIVERGE, "krylov")
    assert float(kr["rmse"]) < 1e-3


@pytest.mark.parametrize("chi", [1.0, rep.CHI_DIVERGE])
def test_warm_start_needs_fewer_iterations(report, chi):
    _, rows = report
    cold, hc = _final(rows, chi, "krylov")
    warm, hw = _final(rows, chi, "krylov_warm")
    assert float(hw[0]["rmse"]) < float(hc[0]["rmse"])  # it starts closer
    assert int(warm["iteration"]) < int(cold["iteration"])
    assert float(warm["rmse"]) < 1e-3  # and ends as accurate


def test_every_k_error_grows_with_k(report):
    _, rows = report
    ev = [r for r in rows if r["study"] == "every" and r["method"] != rep.FOLLOW]
    assert {r["method"] for r in ev} == {"krylov"}  # the test preset's (schema default) method
    ks = sorted({int(r["every"]) for r in ev})
    assert ks == [1, 2, 4]
    mean = {k: sum(float(r["rmse"]) for r in ev if int(r["every"]) == k) / sum(1 for r in ev if int(r["every"]) == k) for k in ks}
    # k = 1 solves every step to the stage's tol (1e-4 residual): its error is at that level
    assert mean[1] < 1e-3
    assert mean[1] < mean[2] < mean[4]
    # with k > 1 only every k-th step runs the solver
    its = [int(r["iteration"]) for r in ev if int(r["every"]) == 4]
    assert sum(i > 0 for i in its) == math.ceil(len(its) / 4)
    # the H_ext-refreshing variant equals the kept H on solve steps and is evaluated on every step
    fol = [r for r in rows if r["study"] == "every" and r["method"] == rep.FOLLOW]
    assert len(fol) == len(ev)
    for a, b in zip(ev, fol):
        if int(a["iteration"]) > 0:
            assert float(a["rmse"]) == float(b["rmse"])


@pytest.mark.parametrize("chi", [1.0, 0.01, rep.CHI_DIVERGE])
def test_warm_start_plus_external_change(report, chi):
    # keeping the particles' own field and adding the external field's change: never costs
    # iterations against the bare earlier solution (measured 1 fewer at every chi)
    _, rows = report
    warm, hw = _final(rows, chi, "krylov_warm")
    shifted, hs = _final(rows, chi, "krylov_warm_shifted")
    assert int(shifted["iteration"]) <= int(warm["iteration"])
    assert float(shifted["rmse"]) < 1e-3
    if chi <= 1.0:
        # and starts closer at moderate chi (measured 2x at chi = 1, 170x at 0.01); at chi = 5 the
        # fluid screens most of the external change (H_in ~ H_ext / (1 + chi) in a layer), so adding
        # all of it overshoots: measured 1.8x farther there, not asserted
        assert float(hs[0]["rmse"]) < float(hw[0]["rmse"])


def test_tolerance_study(report):
    # study 3: the preset's k, two tolerances, the same state and warm start: a looser tol needs no
    # more products per solve, and its solves stay within that tol's error (~ tol: GMRES's residual
    # bounds the relative error by the condition number, ~ 1 + chi); the report names one tol
    out, rows = report
    tr = [r for r in rows if r["study"] == "tol"]
    assert tr and {r["method"] for r in tr} == {rep.FOLLOW}
    tols = sorted({float(r["tol"]) for r in tr})
    assert len(tols) == 2
    per_solve = {}
    for t in tols:
        solves = [r for r in tr if float(r["tol"]) == t and int(r["matvecs"]) > 0]
        assert solves, t
        per_solve[t] = sum(int(r["matvecs"]) for r in solves) / len(solves)
        assert all(float(r["rmse"]) < 10 * t for r in solves)
    assert per_solve[tols[1]] <= per_solve[tols[0]]
    md = (out / "magnetization.md").read_text()
    assert "## 3. Solver tolerance" in md and "**tol = " in md
