"""`ferro-art report accuracy --budget --quick`: the error-budget study runs on real clips (a 1.6 cm
cut, 2 frames at 96 x 54, two values per knob), writes its files, and its picks follow the rule:
the reference is the finest value, a value over the picture or density budget is never picked, and
the pick is the cheapest passing value (ties within budget.TIE: the coarsest).
"""
import argparse
import csv

import pytest

from ferro_art.report import accuracy, budget

# the default preset as the accuracy report was calibrated on (tests/data explains why a frozen copy)
SCENE = "tests/data/accuracy_scene.toml"
KNOBS = [k[0] for k in budget.KNOBS]
SIM = [k[0] for k in budget.KNOBS if k[3] == "sim"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("budget")
    parser = argparse.ArgumentParser()
    parser.add_argument("--arch", default="cpu")
    accuracy.add_arguments(parser)
    args = parser.parse_args([SCENE, "--out", str(out), "--budget", "--quick", "--arch", "cpu"])
    assert accuracy.run(args) == 0
    with open(out / "budget.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("value", "mean_rms", "max_rms", "mean_excess", "mean_floor", "knob_floor", "density_error", "cost"):
            r[k] = float(r[k])
        for k in ("is_preset", "is_reference", "is_floor", "picked", "passes"):
            r[k] = r[k] == "1"
        r["rank"] = budget.rank(r["knob"], r["value"])
    return out, rows


def _knob(rows, knob, floor=False):
    return [r for r in rows if r["knob"] == knob and r["is_floor"] == floor]


def test_files(study):
    out, rows = study
    with open(out / "budget.csv", newline="") as f:
        assert next(csv.reader(f)) == budget.COLUMNS
    with open(out / "budget_frames.csv", newline="") as f:
        frames = list(csv.DictReader(f))
    assert len(frames) == len(rows) * int(budget.QUICK["clip"] * budget.QUICK["fps"])
    for name in ("budget.png", "budget_last_frame.png"):
        assert 1_000 < (out / name).stat().st_size < 400_000, name
    md = (out / "budget.md").read_text()
    assert f"ferro-art report accuracy {SCENE} --out {out} --budget --quick" in md
    assert "## Defaults the budget picks" in md
    # the render knobs' floor: replaying the recorded clip gives the pipeline's own frames
    assert "(max frame RMS 0)" in md
    assert {r["knob"] for r in rows} == set(KNOBS)


def test_reference_and_floor(study):
    _, rows = study
    for knob in KNOBS:
        kr = _knob(rows, knob)
        assert len(kr) == 3, knob  # two values and the reference
        ref = [r for r in kr if r["is_reference"]]
        assert len(ref) == 1 and ref[0]["rank"] == max(r["rank"] for r in kr), knob  # the finest value
        assert ref[0]["mean_rms"] == 0.0 and ref[0]["mean_excess"] == 0.0
        assert sum(r["is_preset"] for r in kr) <= 1
        fl = _knob(rows, knob, floor=True)
        if knob in SIM:
            # the reference again from a displaced start: its RMS against the reference is every value's floor
            assert len(fl) == 1 and fl[0]["value"] == ref[0]["value"]
            assert fl[0]["mean_rms"] > 0.0
            for r in kr:
                assert r["knob_floor"] == pytest.approx(fl[0]["mean_rms"], rel=1e-4)
                # the floor used: the largest of the sim knobs' floor samples
                assert r["mean_floor"] == pytest.approx(max(f["mean_rms"] for f in rows if f["is_floor"]), rel=1e-4)
                if not r["is_reference"]:
                    assert r["mean_excess"] == pytest.approx(r["mean_rms"] - r["mean_floor"], abs=1e-3)
        else:
            assert not fl and all(r["mean_floor"] == 0.0 and r["mean_excess"] == r["mean_rms"] for r in kr)


def test_picks_follow_the_rule(study):
    _, rows = study
    over_seen = 0
    for knob in KNOBS:
        kr = _knob(rows, knob)
        picked = [r for r in kr if r["picked"]]
        assert len(picked) == 1, knob
        p = picked[0]
        for r in kr:
            ok = r["mean_excess"] <= budget.BUDGET_RMS and r["density_error"] <= budget.BUDGET_DENSITY
            assert r["passes"] == ok, (knob, r["value"])
            if not ok:
                over_seen += 1
                assert not r["picked"], (knob, r["value"])
        assert p["passes"]
        ok = [r for r in kr if r["passes"]]
        ties = [r for r in ok if r["cost"] <= (1 + budget.TIE) * min(o["cost"] for o in ok)]
        # of the equally cheap: the preset's value, else the coarsest (or the finer value whose clip it repeats)
        chosen = [r for r in ties if r["is_preset"]] or [min(ties, key=lambda r: r["rank"])]
        if chosen[0]["same_as"] and not chosen[0]["is_preset"]:
            group = [r for r in ok if chosen[0]["same_as"] in (r["same_as"], budget._v(knob, r["value"]))]
            chosen = [r for r in group if r["is_preset"]] or \
                [r for r in group if budget._v(knob, r["value"]) == chosen[0]["same_as"]]
        assert p is chosen[0], knob
    assert over_seen > 0  # the rule was exercised
    # a 24-cell grid is far off the 128-cell reference on real frames (measured ~32/255): never picked
    grid = sorted(_knob(rows, "render.grid"), key=lambda r: r["rank"])
    assert grid[0]["mean_rms"] > 3 * budget.BUDGET_RMS and not grid[0]["picked"] and not grid[0]["passes"]
    march = sorted(_knob(rows, "render.march_step"), key=lambda r: r["rank"])
    assert march[0]["mean_rms"] > march[1]["mean_rms"]  # 4 cells misses what 1 cell finds
    assert not march[0]["picked"]


def test_pick_function():
    def row(value, rms, cost, density=0.001, floor=0.0, ref=False):
        return dict(knob="solver.max_dt", value=value, rank=budget.rank("solver.max_dt", value), mean_rms=rms,
                    mean_excess=rms - floor, density_error=density, cost=cost, is_reference=int(ref), is_floor=0)

    # the cheapest value is over the budget, the next is over the density budget: the third
    rows = [row(8e-3, 2.5, 10.0), row(4e-3, 1.0, 20.0, density=0.02), row(2e-3, 1.9, 40.0), row(1e-3, 0.0, 80.0, ref=True)]
    assert budget.pick(rows) is rows[2]
    assert [r["passes"] for r in rows] == [0, 0, 1, 1] and [r["picked"] for r in rows] == [0, 0, 1, 0]
    # within the floor: rms 9 over a floor of 8 is an excess of 1, inside the budget
    rows = [row(8e-3, 9.0, 10.0, floor=8.0), row(1e-3, 0.0, 80.0, floor=8.0, ref=True)]
    assert budget.pick(rows) is rows[0]
    # equal cost within TIE: the coarser; a finer value measurably cheaper (fewer steps): the finer
    rows = [row(8e-3, 1.0, 10.5), row(4e-3, 0.5, 10.0), row(1e-3, 0.0, 80.0, ref=True)]
    assert budget.pick(rows) is rows[0]
    rows = [row(8e-3, 1.0, 15.0), row(4e-3, 0.5, 10.0), row(1e-3, 0.0, 80.0, ref=True)]
    assert budget.pick(rows) is rows[1]
    # the preset's value among the equally cheap: kept
    rows = [row(8e-3, 1.0, 10.5), row(4e-3, 0.5, 10.0), row(1e-3, 0.0, 80.0, ref=True)]
    rows[1]["is_preset"] = 1
    rows[0]["cost"] = 9.5
    assert budget.pick(rows) is rows[1]
    # a coarser value with the same clip as a finer one stands for it
    rows = [row(8e-3, 1.0, 10.0), row(4e-3, 1.0, 10.0), row(1e-3, 0.0, 80.0, ref=True)]
    rows[0]["same_as"] = "0.004"
    assert budget.pick(rows) is rows[1]
    # ... unless the preset's value gives that clip too (e.g. a march step that does not bind): the preset's
    rows = [row(8e-3, 0.0, 10.0), row(4e-3, 0.0, 10.0), row(1e-3, 0.0, 10.0, ref=True)]
    rows[0]["same_as"] = rows[1]["same_as"] = "0.001"
    rows[1]["is_preset"] = 1
    rows[0]["cost"] = 8.0  # the coarsest is measurably cheaper, yet its clip is the preset's
    assert budget.pick(rows) is rows[1]
    # nothing within the budget (even the reference breaks the density budget): no pick
    rows = [row(8e-3, 5.0, 10.0), row(1e-3, 0.0, 80.0, density=0.02, ref=True)]
    assert budget.pick(rows) is None and not any(r["picked"] for r in rows)
