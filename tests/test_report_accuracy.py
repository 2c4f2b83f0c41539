"""`ferro-art report accuracy --quick`: the report runs, writes its files, and its numbers show
what refining each knob must do (errors shrink as dt, tolerance, grid and march step refine).

The quick report is small (600 SPH particles for 0.04 s, 160 x 90 frames), so the checks are
orderings with margins well inside what it measured (ratios 1.3-2.5), not absolute values.
"""
import argparse
import csv
import math

import pytest

from ferro_art.report import accuracy

# the default preset as the report was calibrated on (tests/data explains why a frozen copy)
SCENE = "tests/data/accuracy_scene.toml"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("accuracy")
    parser = argparse.ArgumentParser()
    parser.add_argument("--arch", default="cpu")
    accuracy.add_arguments(parser)
    args = parser.parse_args([SCENE, "--out", str(out), "--quick", "--arch", "cpu"])
    assert accuracy.run(args) == 0
    with open(out / "accuracy.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return out, rows


def _knob(rows, knob):
    out = []
    for r in rows:
        if r["knob"] == knob:
            d = dict(r, label=r["value"])
            for k in ("value", "error", "cost", "density_error", "level_um", "iterations_per_step", "image_rmse",
                      "height_rms_um", "dt_mean", "steps", "density_error_diff", "position_median_dx"):
                try:
                    d[k] = float(r[k])
                except (KeyError, ValueError):
                    d[k] = math.nan
            d["is_reference"] = r["is_reference"] == "1"
            d["is_default"] = r["is_default"] == "1"
            out.append(d)
    return out


def test_files_and_columns(report):
    out, rows = report
    with open(out / "accuracy.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header == accuracy.COLUMNS
    for name in ("accuracy_dt.png", "accuracy_tolerance.png", "accuracy_magnetization.png", "accuracy_grid.png",
                 "accuracy_march_step.png"):
        p = out / name
        assert p.is_file() and 1_000 < p.stat().st_size < 300_000, name
    md = (out / "accuracy.md").read_text()
    assert f"ferro-art report accuracy {SCENE}" in md.split("## Scenes")[0]
    for knob in ("max_dt", "max_density_error", "magnetization.every", "grid", "march_step"):
        assert any(r["knob"] == knob for r in rows), knob
    # every knob marks the preset's value (the plots' red star) where it is swept
    assert any(r["is_default"] == "1" for r in rows if r["knob"] == "grid")
    assert any(r["is_default"] == "1" for r in rows if r["knob"] == "magnetization.every")


def test_time_step_error_shrinks_with_dt(report):
    _, rows = report
    runs = sorted([r for r in _knob(rows, "max_dt") if not r["is_reference"]], key=lambda r: -r["value"])
    ref = [r for r in _knob(rows, "max_dt") if r["is_reference"]][0]
    coarse, fine = runs[0], runs[-1]
    # density error (the DFSPH constraint violated by the explicit step) and the pool level
    # against the small-dt reference: both smaller at the finer step (measured 0.0123 vs 0.0044, 32 vs 19 um)
    assert coarse["density_error"] > 1.5 * fine["density_error"]
    assert coarse["level_um"] > 1.3 * fine["level_um"]
    assert fine["density_error"] > 0.0 and ref["level_um"] == 0.0
    # the fixed step is honoured (or cut by a stability limit, never exceeded): steps * dt = sim time
    for r in runs + [ref]:
        assert r["dt_mean"] <= r["value"] * (1 + 1e-6)
        assert r["steps"] * r["dt_mean"] == pytest.approx(accuracy.QUICK["sim_time"], rel=1e-3)
    # a smaller step costs more per simulated second
    assert ref["cost"] > coarse["cost"]


def test_tolerance_error_shrinks_and_costs_iterations(report):
    _, rows = report
    runs = sorted(_knob(rows, "max_density_error"), key=lambda r: -r["value"])  # loose -> tight (ref last)
    assert runs[-1]["is_reference"]
    loose, preset = runs[0], runs[1]
    assert preset["is_default"]
    # against the tight-tolerance reference: density error off by 2.5e-3 (tol 0.02) vs 8.4e-4 (tol 5e-4)
    # with the pressure gauge (issue 21; 9.5e-4 vs 1.3e-4 before it), pool level by 6.0 vs 2.6 um,
    # median particle position by 0.094 vs 0.044 spacings
    assert loose["density_error_diff"] > 2.0 * preset["density_error_diff"]
    assert loose["level_um"] > 1.5 * preset["level_um"]
    assert loose["position_median_dx"] > 1.5 * preset["position_median_dx"]
    assert loose["density_error"] > preset["density_error"]
    # a tighter tolerance needs more pressure iterations per step (measured 2.0, 6.3, 37.6)
    its = [r["iterations_per_step"] for r in runs]
    assert its[0] < its[1] < its[2]
    assert its[0] >= 2.0  # the solver's min_iterations


def test_render_errors_shrink_with_grid_and_march_step(report):
    _, rows = report
    grid = sorted(_knob(rows, "grid"), key=lambda r: r["value"])
    assert grid[-1]["is_reference"] and grid[-1]["image_rmse"] == 0.0
    # image RMSE (0..255) and the rendered surface's height against the finest grid: measured
    # 15.9 -> 6.7 and 837 -> 491 um from grid 24 to 48
    assert grid[0]["image_rmse"] > 1.5 * grid[1]["image_rmse"] > 0.0
    assert grid[0]["height_rms_um"] > 1.2 * grid[1]["height_rms_um"] > 0.0
    # without spikes the smooth surface converges faster (measured 518 -> 61 um)
    smooth = sorted(_knob(rows, "grid_no_spikes"), key=lambda r: r["value"])
    assert smooth[0]["height_rms_um"] > 3.0 * smooth[1]["height_rms_um"] > 0.0
    assert smooth[0]["image_rmse"] > 1.5 * smooth[1]["image_rmse"] > 0.0
    march = sorted([r for r in _knob(rows, "march_step") if not r["is_reference"]], key=lambda r: -r["value"])
    errs = [r["image_rmse"] for r in march]
    # 4 -> 2 -> 1 cells: measured 1.96, 1.28, 0.0 (sphere tracing takes larger safe steps anyway)
    assert errs[0] > errs[1] >= errs[2] >= 0.0
    assert errs[0] > 0.2  # a 4-cell step visibly misses thin features


def test_magnetization_summary(report):
    _, rows = report
    every = sorted(_knob(rows, "magnetization.every"), key=lambda r: r["value"])
    errs = [r["error"] for r in every]
    # keeping H for k steps: the error grows with k, the solver work per step falls as 1/k
    assert all(a < b for a, b in zip(errs, errs[1:]))
    its = [r["iterations_per_step"] for r in every]
    assert all(a > b for a, b in zip(its, its[1:]))
    methods = {r["label"]: r for r in _knob(rows, "magnetization.method")}
    # the paper's neighbours-only sum converges to the wrong field (docs/magnetization)
    assert methods["neighbours_fixed_point"]["error"] > 100 * methods["krylov"]["error"]


def test_knee_rule():
    # a curve that keeps paying until the last step: the knee is the finest; a flat one: the coarsest
    mk = lambda e, c: dict(error=e, cost=c, is_reference=False)  # noqa: E731
    paying = [mk(1.0, 1.0), mk(0.3, 1.5), mk(0.01, 2.0)]
    assert accuracy.knee(paying)[0] is paying[-1]
    flat = [mk(1.0, 1.0), mk(0.9, 2.0), mk(0.85, 4.0)]
    assert accuracy.knee(flat)[0] is flat[0]
    bend = [mk(1.0, 1.0), mk(0.1, 2.0), mk(0.09, 4.0)]  # 10x for 2x, then 10 % for 2x
    k, el = accuracy.knee(bend)
    assert k is bend[1] and el[0] > 1 > el[1]
