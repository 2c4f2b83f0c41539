"""Error budget (`ferro-art report accuracy --budget`): the cheapest value of each knob whose
rendered clip looks like the finest value's.

The budget is the picture: a 2 s clip of the magnet's approach, rendered with the knob at a value,
differs from the clip with the knob at its finest value (the reference) by at most BUDGET_RMS of
255 RMS (over the pixels and channels of a frame; mean over the clip's frames), and the interior
density error (mean |rho/rho0 - 1| of interior particles, see accuracy.interior_mask; mean over the
clip's frames) is at most BUDGET_DENSITY. Knobs: solver.max_dt, the DFSPH tolerances
solver.max_density_error and solver.max_divergence_error, magnetization.every, render.grid and
render.march_step; each swept with every other knob at the preset's value.

Noise floor: SPH particle noise is chaotic, and the preset erupts now and then as the spikes set in
and under the closest magnet (splashes whose timing is chaotic too), so two runs whose start differs
by PERTURB spacings (far below anything visible) drift apart: every clip of a sim knob differs from
its reference by that drift too, whatever the knob. For each sim knob the reference is run a second
time from the displaced start; the mean RMS of that clip against the reference is one sample of the
chaos-only difference. The floor is the largest of these samples (one per sim knob: pooled, since
they measure the same drift and scatter widely from one to another), and a value's excess is its
mean RMS minus the floor: the knob may add at most the budget to what chaos alone can do (linear, the
worst case of two differences). Render knobs replay one simulated clip (the preset's settings), so
their floor is 0 (checked: the replay at the preset's values gives the pipeline's own frames) and
the excess is the RMS itself.

The density error of a value is the median over the clip's frames (the mean and the largest are
reported): an eruption compresses interior particles by several percent for a few frames whatever
the settings (the finest settings' clips erupt too), and the median is the solver's accuracy apart
from those frames, where a mean would pick by whether the one clip erupted.

Pick: of the values within the budget (excess and density error; the reference always is, if its
density error is), the cheapest (sim knobs: CPU ms per simulated second of the simulation alone, the
process time of all threads, which other jobs on a shared machine disturb less than wall time; the
wall time is reported too; render knobs: the median wall ms per frame). Costs within TIE of the
cheapest are equal: of those the preset's value if it is one (no change without a measurable gain),
else the coarsest; a value whose clip is bit-identical to a finer one's (the knob does not bind
there) stands for the finer one, which is picked (the preset's value if it gives that clip too).
"""
import copy
import csv
import json
import math
import os
import time
from pathlib import Path

from . import tables
from .accuracy import density_error, interior_mask, small_scene_dict, strongest_keyframe

BUDGET_RMS = 2.0  # of 255: the picture budget
BUDGET_DENSITY = 0.01  # interior density error
TIE = 0.15  # costs within 15 % of the cheapest passing value: a tie (timing noise); see pick()
PERTURB = 1e-4  # of the spacing: the noise-floor run's start displacement (RMS per coordinate)
ERUPTION = 0.02  # a frame whose interior density error exceeds this: an eruption (splash impact) frame
SPIKE_DT = 10.0  # s: the clip's first frame brings the spikes to their steady height (not compared)

# (name, section, key, kind, larger_is_coarser)
KNOBS = (
    ("solver.max_dt", "solver", "max_dt", "sim", True),
    ("solver.max_density_error", "solver", "max_density_error", "sim", True),
    ("solver.max_divergence_error", "solver", "max_divergence_error", "sim", True),
    ("magnetization.every", "magnetization", "every", "sim", True),
    ("render.grid", "render", "grid", "render", False),
    ("render.march_step", "render", "march_step", "render", True),
)

# The full study: a 2.5 x 2.5 cm cut of the preset's pool (~1500 particles), run from its lattice at
# t = 0 with the preset's settings to 4.5 s (as `render` would: a lattice started later, in a strong
# field, erupts); the clip is t = 4.5 .. 6.5 s (the spikes' onset at ~4.8 s, the strongest keyframe
# at 6 s: the magnet rises, then holds), 30 fps, 320 x 180 (the camera moved with the cut: the same
# pixels per mm as the full preset at 640 x 360).
FULL = dict(
    shrink=0.5, t0=0.0, settle=4.5, clip=2.0, fps=None, size=(320, 180),
    values={
        "solver.max_dt": ([4e-3, 2e-3, 1e-3, 5e-4], 2.5e-4),
        "solver.max_density_error": ([2e-2, 1e-2, 5e-3, 2e-3, 1e-3, 5e-4, 2e-4], 1e-5),
        "solver.max_divergence_error": ([1e-1, 3e-2, 1e-2, 3e-3], 1e-3),
        "magnetization.every": ([16, 8, 4, 2], 1),
        "render.grid": ([32, 48, 64, 96, 128, 192], 256),
        "render.march_step": ([4.0, 2.0, 1.0, 0.5, 0.25], 0.1),
    },
)
# --quick (tests): a 1.6 x 1.6 cm cut from its lattice at 7.6 s, 0.1 s clip at 20 fps (2 frames), 96 x 54, two values per knob.
QUICK = dict(
    shrink=0.32, t0=7.6, settle=0.05, clip=0.1, fps=20.0, size=(96, 54),
    values={
        "solver.max_dt": ([4e-3, 1e-3], 5e-4),
        "solver.max_density_error": ([2e-2, 5e-4], 1e-4),
        "solver.max_divergence_error": ([1e-1, 1e-2], 1e-3),
        "magnetization.every": ([8, 2], 1),
        "render.grid": ([24, 96], 128),
        "render.march_step": ([4.0, 1.0], 0.25),
    },
)

COLUMNS = [
    "knob", "value", "is_preset", "is_reference", "is_floor", "picked", "passes", "same_as", "mean_rms", "max_rms",
    "early_rms", "knob_floor", "mean_floor", "mean_excess", "density_error", "density_error_mean", "density_error_max",
    "eruption_frames",
    "cost", "cost_unit", "wall", "steps", "dt_mean", "frames", "n",
]
FRAME_COLUMNS = ["knob", "value", "is_floor", "frame", "t", "rms", "floor", "density_error"]


# --------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------
def clip_scene_dict(scene, cfg):
    """The preset cut to cfg['shrink'] of its width (accuracy.small_scene_dict), with its [render]
    section: cfg['size'] frames, the camera's target moved with the cut and its offset from the
    target scaled by the cut (the pool fills the frame as in the full preset)."""
    d = small_scene_dict(scene, cfg["shrink"])
    r = dict(scene.to_dict().get("render") or {})
    s = cfg["shrink"]
    tgt, pos = r.get("camera_target"), r.get("camera_position")
    if tgt is not None:
        t2 = [tgt[0] * s, tgt[1] * s, tgt[2]]
        if pos is not None:
            r["camera_position"] = [t2[i] + s * (pos[i] - tgt[i]) for i in range(3)]
        r["camera_target"] = t2
    if cfg.get("size"):
        r["width"], r["height"] = cfg["size"]
    if cfg.get("fps"):
        r["fps"] = cfg["fps"]
    d["render"] = r
    return d


def with_knob(d, knob, value):
    section, key = _spec(knob)[1:3]
    d = copy.deepcopy(d)
    d[section] = dict(d.get(section) or {}, **{key: value})
    return d


def _spec(knob):
    return next(k for k in KNOBS if k[0] == knob)


def rank(knob, value):
    """Larger is finer."""
    return -float(value) if _spec(knob)[4] else float(value)


# --------------------------------------------------------------------------------------
# clips
# --------------------------------------------------------------------------------------
STATE_FIELDS = ("x", "v", "k", "kv")


def settle(pipe, t0, seconds):
    sim = pipe.sim
    sim.time = t0
    sim.advance(seconds)
    snap = {f: getattr(sim.p, f).to_numpy() for f in STATE_FIELDS}
    snap.update(time=sim.time, dt=sim.dt, max_speed=float(sim.stats.max_speed), n=sim.n,
                warm_dt=getattr(sim.pressure, "warm_dt", lambda: None)())
    return snap


def frame_rms(a, b):
    import numpy as np

    d = a.astype(np.float64) - b.astype(np.float64)
    return float(np.sqrt(np.mean(d * d)))


def run_clip(pipe, scene_dict, snap, cfg, perturb_seed=None, record=False):
    """Reset the pipeline to ``scene_dict``, start from ``snap`` (positions displaced by PERTURB
    spacings with ``perturb_seed``), then frame 0 (1/fps, spikes brought to steady height, not
    compared) and frames 1..N (N = clip * fps) the way `render` makes them. Returns the frames,
    per-frame interior density errors and the simulation's cost."""
    import numpy as np

    from ..scene import load_preset

    scene = load_preset(scene_dict)
    pipe.reset(scene)
    sim = pipe.sim
    x = snap["x"].copy()
    if perturb_seed is not None:
        rng = np.random.default_rng(perturb_seed)
        x[: snap["n"]] += (rng.normal(0.0, PERTURB * sim.p.spacing, (snap["n"], 3))).astype(x.dtype)
    sim.p.x.from_numpy(x)
    for f in STATE_FIELDS[1:]:
        getattr(sim.p, f).from_numpy(snap[f])
    sim.time, sim.dt = snap["time"], min(snap["dt"], float(scene.solver.max_dt))
    if snap.get("warm_dt") is not None:
        sim.pressure.set_warm_dt(snap["warm_dt"])  # k and kv were solved at these steps
    fps = float(pipe.render_cfg.fps)
    n_frames = int(round(cfg["clip"] * fps))
    t_start = sim.time
    out = dict(frames=[], density=[], render_ms=[], xs=[], Hs=[], t=[])
    sim_ms = cpu_ms = simulated = 0.0
    steps0 = sim.steps
    mark = {}

    def after_sim(_pipe):
        mark["cpu"] = time.process_time()

    rho0 = scene.material.rest_density
    for k in range(n_frames + 1):
        target = t_start + (k + 1) / fps
        c0 = time.process_time()
        img, info = pipe.frame({}, target - sim.time, SPIKE_DT if k == 0 else 1.0 / fps, before_render=after_sim)
        if k == 0:
            steps0 = sim.steps
        else:
            sim_ms += info.sim_ms
            cpu_ms += 1e3 * (mark["cpu"] - c0)
            simulated += info.simulated
            out["frames"].append(img)
            out["render_ms"].append(info.render_ms)
            xf = sim.positions().astype(float)
            mask = interior_mask(xf, sim.h, sim.size, sim.p.spacing)
            out["density"].append(density_error(sim.densities() / rho0, mask))
            out["t"].append(sim.time)
        if record:
            out["xs"].append(sim.positions().copy())
            H = sim.magnetic_field()
            out["Hs"].append(None if H is None else H.copy())
    steps = sim.steps - steps0
    out.update(cost=cpu_ms / max(simulated, 1e-12), wall=sim_ms / max(simulated, 1e-12), steps=steps,
               dt_mean=simulated / max(steps, 1), n=sim.n, simulated=simulated)
    return out


def replay(renderer, clip, fps, march_step=None):
    """Render the recorded clip again (frame 0 with SPIKE_DT, then 1/fps); frames 1..N and ms each."""
    from ..scene import with_changes

    if march_step is not None:
        renderer.cfg = with_changes(renderer.cfg, march_step=march_step)
    renderer.reset_spikes()
    frames, ms = [], []
    for k, (x, H) in enumerate(zip(clip["xs"], clip["Hs"])):
        t = time.perf_counter()
        img = renderer.render_numpy(x, H, dt=SPIKE_DT if k == 0 else 1.0 / fps)
        if k > 0:
            ms.append(1e3 * (time.perf_counter() - t))
            frames.append(img)
    return frames, ms


# --------------------------------------------------------------------------------------
# rows and the pick
# --------------------------------------------------------------------------------------
def _early(rms):
    """Frames in the clip's first quarter (before the chaotic divergence has grown)."""
    return max(1, len(rms) // 4)


def make_row(knob, value, preset_value, is_ref, rms, density, cost, cost_unit, clip=None, is_floor=False):
    """One value's row; its floor and excess are set by :func:`apply_floor`."""
    import numpy as np

    clip = clip or {}
    return dict(knob=knob, value=value, rank=rank(knob, value),
                is_preset=int(not is_floor and math.isclose(float(value), float(preset_value), rel_tol=1e-9)),
                is_reference=int(is_ref and not is_floor), is_floor=int(is_floor), picked=0, passes=0,
                mean_rms=float(np.mean(rms)), max_rms=float(np.max(rms)), early_rms=float(np.mean(rms[:_early(rms)])),
                knob_floor=0.0, mean_floor=0.0, mean_excess=float(np.mean(rms)),
                density_error=float(np.median(density)), density_error_mean=float(np.mean(density)),
                density_error_max=float(np.max(density)), eruption_frames=int(sum(d > ERUPTION for d in density)),
                cost=float(cost), cost_unit=cost_unit,
                wall=clip.get("wall"), steps=clip.get("steps"), dt_mean=clip.get("dt_mean"), frames=len(rms),
                n=clip.get("n"), same_as="", _rms=list(rms), _density=list(density))


def apply_floor(rows, floor):
    """Set the floor (mean RMS of the chaos-only clips) and the excess = mean RMS - floor; the
    reference's excess is 0 (it is the clip compared against)."""
    for r in rows:
        if r["is_floor"]:
            continue
        r["mean_floor"] = floor
        r["mean_excess"] = 0.0 if r["is_reference"] else r["mean_rms"] - floor


def passes(r, budget_rms=BUDGET_RMS, budget_density=BUDGET_DENSITY):
    return (not r.get("is_floor")) and r["mean_excess"] <= budget_rms and r["density_error"] <= budget_density


def pick(rows, budget_rms=BUDGET_RMS, budget_density=BUDGET_DENSITY, tie=TIE):
    """The picked row of one knob (None: no value within the budget); marks ``passes``/``picked``.

    Of the passing values, those within ``tie`` of the cheapest's cost are equal: the preset's value
    if it is one of them (no change without a measurable gain), else the coarsest. A value whose clip
    is bit-identical to a finer value's (``same_as``: the knob does not bind) stands for that finer
    value, which is picked instead (the preset's value if it gives that clip too)."""
    for r in rows:
        r["passes"] = int(passes(r, budget_rms, budget_density))
        r["picked"] = 0
    ok = [r for r in rows if r["passes"]]
    if not ok:
        return None
    cheapest = min(r["cost"] for r in ok)
    ties = [r for r in ok if r["cost"] <= (1.0 + tie) * cheapest]
    preset = [r for r in ties if r.get("is_preset")]
    best = preset[0] if preset else min(ties, key=lambda r: r["rank"])
    if best.get("same_as") and not best.get("is_preset"):
        same = [r for r in ok if best["same_as"] in (r.get("same_as"), _v(r["knob"], r["value"]))]
        best = next((r for r in same if r.get("is_preset")), None) or \
            next((r for r in same if _v(r["knob"], r["value"]) == best["same_as"]), best)
    best["picked"] = 1
    return best


def mark_identical(rows, frames_of):
    """``same_as``: the finest other value whose clip is bit-identical (the knob does not bind there)."""
    import numpy as np

    vals = sorted([r for r in rows if not r["is_floor"]], key=lambda r: -r["rank"])
    for i, r in enumerate(vals):
        for q in vals[:i]:
            a, b = frames_of[r["value"]], frames_of[q["value"]]
            if a is b or (len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))):
                r["same_as"] = _v(r["knob"], q["value"])
                break


# --------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------
def _key(d, perturb):
    return json.dumps([d["solver"], d.get("magnetization"), perturb], sort_keys=True)


def study(scene, cfg, arch, log):
    """All rows (sorted coarse -> fine per knob, the floor last) and the study's metadata."""
    import numpy as np

    from ..run.pipeline import Pipeline
    from ..scene import load_preset

    base = clip_scene_dict(scene, cfg)
    pipe = Pipeline(load_preset(base), arch=arch, render=True)
    t = time.perf_counter()
    snap = settle(pipe, cfg["t0"], cfg["settle"])
    log(f"settled {cfg['settle']:g} s from t = {cfg['t0']:g} s ({snap['n']} particles): max speed "
        f"{snap['max_speed']:.3f} m/s, {time.perf_counter() - t:.0f} s")
    fps = float(pipe.render_cfg.fps)
    cache = {}

    def clip(d, perturb=None, record=False):
        k = _key(d, perturb)
        if k not in cache or (record and not cache[k]["xs"]):
            t = time.perf_counter()
            cache[k] = run_clip(pipe, d, snap, cfg, perturb_seed=perturb, record=record)
            c = cache[k]
            log(f"    clip: {c['steps']} steps, {c['cost']:.0f} CPU ms ({c['wall']:.0f} wall ms) per simulated s, "
                f"density error median {np.median(c['density']):.4f} max {np.max(c['density']):.4f}, "
                f"{time.perf_counter() - t:.0f} s")
        return cache[k]

    preset = {}
    for knob, section, key, _, _ in KNOBS:
        sec = base.get(section) or {}
        preset[knob] = sec.get(key, getattr(getattr(scene, section), key))
    unit = "CPU ms per simulated s"
    sim_rows, floors, seed = {}, [], int(scene.seed) + 1
    for knob, _, _, kind, _ in KNOBS:
        if kind != "sim" or (knob == "magnetization.every" and not scene.magnets):
            continue
        values, ref_v = cfg["values"][knob]
        log(f"{knob}: reference {ref_v:g}")
        ref = clip(with_knob(base, knob, ref_v))
        log(f"  {knob} = {ref_v:g} (reference, start displaced by {PERTURB:g} spacings): the noise floor")
        fl_clip = clip(with_knob(base, knob, ref_v), perturb=seed)
        floor = [frame_rms(a, b) for a, b in zip(fl_clip["frames"], ref["frames"])]
        kr = [make_row(knob, ref_v, preset[knob], True, [0.0] * len(floor), ref["density"], ref["cost"], unit, ref)]
        frames_of = {ref_v: ref["frames"]}
        for v in values:
            log(f"  {knob} = {v:g}")
            c = clip(with_knob(base, knob, v), record=math.isclose(float(v), float(preset[knob])))
            rms = [frame_rms(a, b) for a, b in zip(c["frames"], ref["frames"])]
            kr.append(make_row(knob, v, preset[knob], False, rms, c["density"], c["cost"], unit, c))
            frames_of[v] = c["frames"]
            log(f"    mean RMS {kr[-1]['mean_rms']:.2f} (this knob's floor {np.mean(floor):.2f})")
        frow = make_row(knob, ref_v, preset[knob], True, floor, fl_clip["density"], fl_clip["cost"], unit, fl_clip,
                        is_floor=True)
        log(f"    floor: mean RMS {frow['mean_rms']:.2f}, max {frow['max_rms']:.2f}")
        for r in kr:
            r["knob_floor"] = frow["mean_rms"]
            r["_floor"] = floor
        frow["_floor"] = [0.0] * len(floor)
        mark_identical(kr, frames_of)
        floors.append(frow["mean_rms"])
        sim_rows[knob] = sorted(kr, key=lambda r: r["rank"]) + [frow]
    # the floor: the largest of the sim knobs' chaos-only clips (each is one sample of the same drift)
    floor_all = max(floors) if floors else 0.0
    rows = []
    for knob, kr in sim_rows.items():
        apply_floor(kr, floor_all)
        pick(kr)
        rows += kr

    # render knobs: replay the preset's clip (every sim knob at its preset value)
    pclip = clip(base, record=True)
    r0 = pipe.renderer
    own = pclip["frames"]
    check, _ = replay(r0, pclip, fps)
    replay_rms = max(frame_rms(a, b) for a, b in zip(check, own))
    log(f"render knobs: replay of the preset clip against the pipeline's frames: max RMS {replay_rms:.3g}")
    from .accuracy import make_renderer

    clip_scene = load_preset(base)
    n = pclip["n"]
    for knob in ("render.grid", "render.march_step"):
        values, ref_v = cfg["values"][knob]
        log(f"{knob}: reference {ref_v:g}")
        results = {}
        for v in [ref_v] + list(values):
            if knob == "render.grid":
                if int(v) == int(r0.cfg.grid):
                    r = r0
                else:
                    r = make_renderer(clip_scene, n, cfg.get("size"), grid=int(v))
                frames, ms = replay(r, pclip, fps)
                if r is not r0:
                    del r
            else:
                frames, ms = replay(r0, pclip, fps, march_step=float(v))
            results[v] = (frames, float(np.median(ms)))
            log(f"  {knob} = {v:g}: {results[v][1]:.0f} ms per frame")
        if knob == "render.march_step":
            from ..scene import with_changes

            r0.cfg = with_changes(r0.cfg, march_step=float(preset[knob]))
        ref_frames = results[ref_v][0]
        kr = []
        for v, (frames, ms) in results.items():
            rms = [frame_rms(a, b) for a, b in zip(frames, ref_frames)]
            kr.append(make_row(knob, v, preset[knob], v == ref_v, rms, pclip["density"], ms, "ms per frame", pclip))
            kr[-1]["_floor"] = [0.0] * len(rms)
        mark_identical(kr, {v: f for v, (f, _) in results.items()})
        apply_floor(kr, 0.0)
        pick(kr)
        rows += sorted(kr, key=lambda r: r["rank"])
    ref_key = _key(with_knob(base, "solver.max_dt", cfg["values"]["solver.max_dt"][1]), None)
    meta = dict(n=snap["n"], fps=fps, frames=int(round(cfg["clip"] * fps)), width=int(pipe.render_cfg.width),
                height=int(pipe.render_cfg.height), t_start=snap["time"], settle_speed=snap["max_speed"],
                replay_rms=replay_rms, preset=preset, size=base["container"]["size"], floor=floor_all,
                spacing=float(scene.particles.spacing),
                floors=floors, camera_position=base["render"].get("camera_position"),
                camera_target=base["render"].get("camera_target"),
                ref_frame=cache.get(ref_key, pclip)["frames"][-1], preset_frame=own[-1])
    return rows, meta


# --------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------
def write_frames_csv(path, rows, fps, t_start):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FRAME_COLUMNS)
        w.writeheader()
        for r in rows:
            for i, (rms, fl, de) in enumerate(zip(r["_rms"], r["_floor"], r["_density"])):
                w.writerow(dict(knob=r["knob"], value=tables.cell(r["value"]), is_floor=r["is_floor"], frame=i + 1,
                                t=f"{t_start + (i + 2) / fps:.4f}", rms=f"{rms:.4g}", floor=f"{fl:.4g}",
                                density_error=f"{de:.4g}"))


def _v(knob, v):
    return f"{int(v)}" if knob in ("render.grid", "magnetization.every") else f"{float(v):g}"


def plot(path, rows, fps, plt):
    """Per knob: each value's per-frame RMS against the reference over the clip (the floor dashed,
    the budget dotted), and a second row: mean RMS against cost (the floor dashed, floor + budget
    dotted, the pick starred)."""
    knobs = [k[0] for k in KNOBS if any(r["knob"] == k[0] for r in rows)]
    fig, axs = plt.subplots(2, len(knobs), figsize=(3.3 * len(knobs), 6.4), squeeze=False)
    for j, knob in enumerate(knobs):
        kr = [r for r in rows if r["knob"] == knob]
        ax = axs[0][j]
        cand = [r for r in kr if not r["is_floor"] and not r["is_reference"]]
        cmap = plt.get_cmap("viridis")
        for i, r in enumerate(cand):
            ts = [(k + 1) / fps for k in range(len(r["_rms"]))]
            ax.plot(ts, r["_rms"], "-", color=cmap(i / max(1, len(cand) - 1)), lw=1.2 if r["picked"] else 0.8,
                    label=_v(knob, r["value"]) + (" *" if r["picked"] else ""))
        fl = [r for r in kr if r["is_floor"]]
        if fl:
            ts = [(k + 1) / fps for k in range(len(fl[0]["_rms"]))]
            ax.plot(ts, fl[0]["_rms"], "k--", lw=1.2, label="this knob's floor")
        ax.axhline(BUDGET_RMS, color="red", ls=":", lw=1)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_title(knob, fontsize=9)
        ax.set_xlabel("t in clip [s]", fontsize=8)
        if j == 0:
            ax.set_ylabel("frame RMS vs reference [1/255]", fontsize=8)
        ax.legend(fontsize=6, ncol=2)
        ax.grid(True, alpha=0.3)
        ax = axs[1][j]
        pts = [r for r in kr if not r["is_floor"]]
        ys = [max(r["mean_rms"], 1e-2) for r in pts]
        ax.plot([r["cost"] for r in pts], ys, "o-", ms=4)
        for r, y in zip(pts, ys):
            ax.annotate(_v(knob, r["value"]) + (" ref" if r["is_reference"] else ""), (r["cost"], y),
                        textcoords="offset points", xytext=(3, 3), fontsize=6)
            if r["picked"]:
                ax.plot([r["cost"]], [y], "*", color="red", ms=13, zorder=5, label="picked")
            if r["is_preset"]:
                ax.plot([r["cost"]], [y], "s", mfc="none", mec="k", ms=9, zorder=4, label="preset")
        f0 = pts[0]["mean_floor"] if pts else 0.0
        if fl:
            ax.axhline(f0, color="k", ls="--", lw=1, label=f"floor {f0:.2f}")
        ax.axhline(f0 + BUDGET_RMS, color="red", ls=":", lw=1, label=f"floor + budget {BUDGET_RMS:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(pts[0]["cost_unit"] if pts else "", fontsize=8)
        if j == 0:
            ax.set_ylabel("mean RMS vs reference [1/255]", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"error budget: clip difference against the finest value (budget {BUDGET_RMS:g}/255 RMS)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _table(rows):
    L = ["| knob | value | mean RMS [1/255] | max frame RMS | excess over floor | density err median (max) "
         f"| frames > {100 * ERUPTION:g} % | cost | steps | same clip as | picked |",
         "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---:|"]
    for r in rows:
        v = _v(r["knob"], r["value"])
        tag = " floor" if r["is_floor"] else (" ref" if r["is_reference"] else "")
        if r["is_preset"]:
            v = f"**{v}** (preset)"
        sim = r["cost_unit"] != "ms per frame"
        cost = f"{r['cost']:.0f} CPU ms/sim s ({r['wall']:.0f} wall)" if sim else f"{r['cost']:.0f} ms/frame"
        mark = "**yes**" if r["picked"] else ("" if r["is_floor"] else ("ok" if r["passes"] else "over"))
        excess = "(floor sample)" if r["is_floor"] else f"{r['mean_excess']:.2f}"
        steps = str(r["steps"]) if sim and r["steps"] is not None else ""
        L.append(f"| {r['knob']} | {v}{tag} | {r['mean_rms']:.2f} | {r['max_rms']:.2f} | {excess} | "
                 f"{100 * r['density_error']:.2f} % ({100 * r['density_error_max']:.1f} %) | {r['eruption_frames']} | "
                 f"{cost} | {steps} | "
                 f"{r.get('same_as', '')} | {mark} |")
    return L


def findings(rows, meta):
    """Sentences computed from the numbers (so a rerun states its own)."""
    L = []
    floors = meta.get("floors") or []
    if floors:
        L.append(f"- Floor: the chaos-only clips (each sim knob's reference from a start displaced by {PERTURB:g} "
                 f"spacings) differ from their references by {', '.join(f'{f:.2f}' for f in floors)} (mean RMS over the "
                 f"clip): the floor is {meta['floor']:.2f}/255"
                 + (f", {meta['floor'] / BUDGET_RMS:.1f}x the budget: over a {meta['frames'] / meta['fps']:g} s clip, "
                    "chaotic divergence, not the knobs, sets the clip difference of every sim knob, and the budget can "
                    "only be applied to the excess over it" if meta["floor"] > BUDGET_RMS else "") + ".")
    sim = [r for r in rows if r["cost_unit"] != "ms per frame"]
    if sim:
        # distinct clips only (a clip shared by several knobs' preset rows counts once)
        seen, clips = set(), []
        for r in sim:
            key = (r["is_floor"], r["knob"] if (r["is_floor"] or not r["is_preset"]) else "preset",
                   r["value"] if (r["is_floor"] or not r["is_preset"]) else 0)
            if key not in seen and not r.get("same_as"):
                seen.add(key)
                clips.append(r)
        erupt = [r for r in clips if r["eruption_frames"]]
        L.append(f"- Eruptions (frames with an interior density error > {100 * ERUPTION:g} %, up to "
                 f"{100 * max(r['density_error_max'] for r in sim):.0f} %: splash impacts) in {len(erupt)} of "
                 f"{len(clips)} distinct sim clips: " + (", ".join(
                     f"{r['knob']} = {_v(r['knob'], r['value'])}{' (floor)' if r['is_floor'] else ''}: "
                     f"{r['eruption_frames']}" for r in erupt) or "none")
                 + ".")
        refs = {r["knob"]: r for r in sim if r["is_reference"]}
        odd = [r["knob"] for r in sim if r["is_floor"] and r["knob"] in refs
               and bool(r["eruption_frames"]) != bool(refs[r["knob"]]["eruption_frames"])]
        if odd:
            L[-1] += (" Whether a clip erupts is itself chaotic (the floor run of " + ", ".join(f"`{k}`" for k in odd)
                      + " erupts where its reference does not, or the other way round), so one clip per value does not "
                      "tell whether a setting makes eruptions likelier.")
    for knob in [k[0] for k in KNOBS]:
        kr = [r for r in rows if r["knob"] == knob]
        if not kr:
            continue
        fl = [r for r in kr if r["is_floor"]]
        cand = [r for r in kr if not r["is_floor"] and not r["is_reference"]]
        p = [r for r in kr if r["picked"]]
        pre = [r for r in kr if r["is_preset"]]
        s = f"- `{knob}`: "
        if fl and cand:
            f = fl[0]
            s += (f"its own floor sample {f['mean_rms']:.2f} mean / {f['max_rms']:.2f} max per frame; the values' mean "
                  f"RMS {min(r['mean_rms'] for r in cand):.2f}..{max(r['mean_rms'] for r in cand):.2f}. In the clip's "
                  f"first quarter (before the drift grows) the floor sample is {f['early_rms']:.2f} and the values "
                  + ", ".join(f"{_v(knob, r['value'])}: {r['early_rms']:.2f}" for r in cand) + ". ")
        same = [r for r in cand if r.get("same_as")]
        if same:
            s += ("Bit-identical clips (the knob does not bind there): "
                  + ", ".join(f"{_v(knob, r['value'])} = {r['same_as']}" for r in same) + ". ")
        over = [r for r in cand if r["mean_excess"] > BUDGET_RMS]
        if over:
            s += "Over the picture budget: " + ", ".join(
                f"{_v(knob, r['value'])} ({r['mean_excess']:+.2f})" for r in over) + ". "
        over_d = [r for r in cand if r["density_error"] > BUDGET_DENSITY]
        if over_d:
            s += "Over the density budget: " + ", ".join(
                f"{_v(knob, r['value'])} ({100 * r['density_error']:.2f} %)" for r in over_d) + ". "
        if p:
            s += f"Picked **{_v(knob, p[0]['value'])}**" + (" (the reference: nothing coarser is within the budget)"
                                                              if p[0]["is_reference"] else "")
            if pre and pre[0] is not p[0]:
                s += (f"; the preset's {_v(knob, pre[0]['value'])}: excess {pre[0]['mean_excess']:.2f}, cost "
                      f"{pre[0]['cost']:.0f} against {p[0]['cost']:.0f} {p[0]['cost_unit']}")
            s += "."
        else:
            s += "No value within the budget."
        L.append(s)
    return L


def write_markdown(path, cmd, preset_path, meta, cfg, rows, elapsed, machine):
    picks = [r for r in rows if r["picked"]]
    L = [f"# Error budget: defaults from the picture ({preset_path})", "", "Regenerate with:", "", "```", cmd, "```", "",
         f"Machine: {machine}; shared with other jobs, so times carry ~20 % noise (wall more than CPU). Whole study: "
         f"{elapsed / 60:.1f} min.",
         "", "## Budget and rule", "",
         f"A knob's value is within the budget when the clip rendered with it differs from the clip with the knob at "
         f"its finest value (the reference) by at most **{BUDGET_RMS:g}/255 RMS** (RMS over a frame's pixels and "
         f"channels in 0..255 units, frame k against the reference's frame k, mean over the clip's frames; for the "
         f"sim knobs: above the noise floor, below) and the interior density error (mean |rho/rho0 - 1| of particles "
         f"with >= 85 % of a full support's neighbours, walls included; the median over the clip's frames, below) is "
         f"at most **{100 * BUDGET_DENSITY:g} %**. Every other knob is at the preset's value, not at its finest: the "
         "defaults are used together, each knob's effect is judged in the company it ships with, and all-finest "
         "clips would cost ~10x more (dt 2.5e-4 with tolerance 1e-5 and every = 1) than the study's time allows.", "",
         f"**Noise floor.** SPH particle noise is chaotic, and the preset erupts now and then as the spikes set in and "
         "under the closest magnet (splashes up the walls: the committed media/default.mp4 at t ~ 7 s; here the "
         f"floor samples' worst frame is {max([r['max_rms'] for r in rows if r['is_floor']] or [0.0]):.0f}/255 RMS "
         "off), at chaotic times too. Two runs whose start differs by "
         f"{PERTURB:g} spacings ({PERTURB * meta['spacing'] * 1e6:g} um; the preset has no jitter, so another seed "
         "alone changes nothing) drift apart: for each sim knob its reference is run again from that displaced "
         "start, and that clip's mean RMS against the reference is one sample of the chaos-only difference. The "
         "**floor** is the largest of these samples (pooled over the sim knobs: they measure the same drift, and one "
         "sample scatters widely), and a value's **excess** is its mean RMS minus the floor: the knob may add at most "
         "the budget to what chaos alone can do (a linear sum, the worst case of two differences; a quadrature "
         "sqrt(rms^2 - floor^2) with a floor >> the budget would leave a margin far inside the samples' scatter). "
         "The render knobs replay one simulated clip (the preset's settings) with each renderer, so their floor is 0 "
         f"and the budget is the plain RMS: the replay at the preset's values reproduces the pipeline's own frames "
         f"(max frame RMS {meta['replay_rms']:.3g}).", "",
         "**Density error.** The median over the clip's frames (mean and largest in the CSV; the largest in the "
         "table): an eruption compresses interior particles by several percent for a few frames whatever the settings "
         "(the finest settings' clips erupt too), so a mean would pick by whether the one clip erupted.", "",
         f"**Pick.** Of the values within the budget (the reference always is, if its density error is), the "
         f"cheapest: sim knobs by CPU ms per simulated second of the simulation alone (process time of all threads "
         f"in the frame loop of `render`, rendering excluded; other jobs on the shared machine disturb it less than "
         f"the wall time, which is shown in brackets), render knobs by the median wall ms per frame. Costs within "
         f"{100 * TIE:.0f} % of the cheapest count as equal (timing noise): of those the preset's value if it is one "
         "(no change without a measurable gain), else the coarsest. A value whose clip is bit-identical to a finer "
         "value's (the knob does not bind: 'same clip as') stands for that finer value, which is picked (the "
         "preset's value if it gives that clip too): the coarser value's own effect was not tested by the clip.", "",
         "## Scene", "",
         f"The preset's pool cut to {cfg['shrink']:g} of its width in x and y ("
         + " x ".join(f"{v * 100:.3g}" for v in meta["size"]) + " cm container; same spacing, depth, material, "
         f"solver; the magnet moved with the cut): N = {meta['n']} particles. From the seeded lattice at "
         f"t = {cfg['t0']:g} s it runs {cfg['settle']:g} s with the preset's settings (as `render` would run it: the "
         "field rises slowly, the mound forms; a lattice dropped into the strong field of later keyframes erupts "
         f"instead; max speed at the end {meta['settle_speed']:.3f} m/s), and every clip starts from that state "
         f"at t = {meta['t_start']:g} s: frame 0 (1/{meta['fps']:g} s later; spikes brought to their steady height, "
         f"not compared), then {meta['frames']} frames at {meta['fps']:g} fps, {cfg['clip']:g} s, through the "
         f"keyframe of the strongest field (t = {strongest_keyframe_t(meta):g} s: the magnet at its closest, then holding), made as `render` "
         f"makes them (Pipeline.frame). Frames {meta['width']} x {meta['height']}; the camera's target moved with the "
         f"cut and its offset from the target scaled by {cfg['shrink']:g} (position "
         f"{_vec(meta['camera_position'])}, target {_vec(meta['camera_target'])}): the pool fills the frame as in the "
         f"full preset, at the same pixels per mm as the preset's 640 x 360.", "",
         "## Result", ""]
    L += _table(rows)
    L += ["", "![per-frame RMS and cost](budget.png)", "",
          "Last frame of the max_dt reference clip (left) and of the preset's clip (right):", "",
          "![frames](budget_last_frame.png)", "", "## Findings", ""]
    L += findings(rows, meta)
    L += ["", "## Defaults the budget picks", "", "| key | preset | picked |", "|---|---:|---:|"]
    for r in picks:
        L.append(f"| `{r['knob']}` | {_v(r['knob'], meta['preset'][r['knob']])} | **{_v(r['knob'], r['value'])}** |")
    L += ["", "(`magnetization.tol` = 1e-3 is set by docs/magnetization's study 3; not swept here.)",
          "", "Per-frame numbers: budget_frames.csv; the table: budget.csv.", ""]
    Path(path).write_text("\n".join(L) + "\n")


def strongest_keyframe_t(meta):
    return meta.get("strongest_keyframe", math.nan)


def _vec(v):
    return "auto" if v is None else "(" + ", ".join(f"{c * 100:.3g}" for c in v) + ") cm"


def plot_frames(path, meta, plt):
    import numpy as np

    a, b = meta["ref_frame"], meta["preset_frame"]
    fig, axs = plt.subplots(1, 2, figsize=(2 * a.shape[1] / 80, a.shape[0] / 80 + 0.3))
    for ax, img, title in ((axs[0], a, "max_dt reference"), (axs[1], b, "preset")):
        ax.imshow(np.asarray(img))
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run_budget(args, cfg=None) -> int:
    import platform
    import sys

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("ferro-art report accuracy --budget: matplotlib is missing; install the 'report' extra", file=sys.stderr)
        return 2
    from ..engine import backend
    from ..scene import PresetError, load_preset

    t_all = time.perf_counter()
    try:
        scene = load_preset(args.preset)
    except PresetError as e:
        print(f"ferro-art report accuracy: {e}", file=sys.stderr)
        return 2
    arch = backend.init(getattr(args, "arch", "auto"))
    cfg = cfg or (QUICK if args.quick else FULL)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(msg, flush=True)

    log(f"error budget: {args.preset}, {'quick' if args.quick else 'full'}, arch {arch}")
    rows, meta = study(scene, cfg, arch, log)
    meta["strongest_keyframe"] = strongest_keyframe(scene)
    # full precision: the picks can be recomputed from the file (tests do)
    tables.write_csv(out / "budget.csv", rows, COLUMNS, digits=None)
    write_frames_csv(out / "budget_frames.csv", rows, meta["fps"], meta["t_start"])
    plot(out / "budget.png", rows, meta["fps"], plt)
    plot_frames(out / "budget_last_frame.png", meta, plt)
    parts = ["ferro-art report accuracy", args.preset, "--out", args.out, "--budget"]
    if args.quick:
        parts.append("--quick")
    if getattr(args, "arch", "auto") != "auto":
        parts += ["--arch", args.arch]
    machine = f"{platform.machine()} {platform.system()}, Taichi {arch}, {os.cpu_count()} CPU cores"
    write_markdown(out / "budget.md", " ".join(parts), args.preset, meta, cfg, rows, time.perf_counter() - t_all,
                   machine)
    log("picks: " + ", ".join(f"{r['knob']} = {_v(r['knob'], r['value'])}" for r in rows if r["picked"]))
    log(f"wrote {out}/budget.md, budget.csv, budget_frames.csv, budget.png, budget_last_frame.png in "
        f"{time.perf_counter() - t_all:.0f} s")
    return 0
