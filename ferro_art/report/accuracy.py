"""Accuracy report: error against run time for each approximation knob of a preset.

Knobs (each swept with everything else at the preset's value; errors against a run of the same
scene with the knob set much finer than any user would, the "reference"):

1. time step ``solver.max_dt`` (a fixed step: ``step(max_dt=dt)`` with ``solver.max_dt = dt``, so
   only the CFL/acceleration/capillary limits can cut it; the mean dt taken is reported);
2. DFSPH tolerance ``solver.max_density_error``;
3. magnetization solver (method, ``magnetization.every``): summarised from docs/magnetization's CSV
   (its own report, ``ferro_art/report/magnetization.py``), or a small run of it when the CSV is missing;
4. surface grid resolution ``render.grid`` (with the spike mapping on): image and surface-geometry
   difference of frames of one particle state;
5. ray-march step ``render.march_step``: image difference, ms per frame.

SPH error measures after a fixed simulated time (particles keep their identity, the start is the
same seeded lattice, so particle i of two runs can be compared):
- density error: mean |rho/rho0 - 1| of interior particles (>= 85 % of the neighbour count of a
  full support, the walls counted as the neighbours their image gives: the free surface's deficit
  is no solver error);
- position: RMS over particles of |x_i - x_i,ref|, in particle spacings;
- surface: RMS over xy columns (2 spacings wide) of the top particle's height minus the reference's, um.

``--budget``: the error-budget study instead (ferro_art/report/budget.py: defaults picked from the
rendered picture), written beside this report as budget.md / .csv / .png.

Nothing heavy (taichi, matplotlib) is imported at module import time: the CLI lists reports by
importing them.
"""
import csv
import math
import os
import time
from pathlib import Path

from . import tables

DEFAULT_PRESET = "presets/default.toml"
MAG_CSV = "docs/magnetization/magnetization.csv"

# The full report: a 2.5 x 2.5 cm cut of the preset's pool (same spacing and depth, ~1500 particles),
# 0.25 s simulated from t = 0.75 of the last keyframe; frames of the full preset at its last keyframe.
FULL = dict(
    shrink=0.5, settle=0.5, sim_time=0.2,
    dts=[4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4], dt_ref=1.25e-4,
    tols=[2e-2, 1e-2, 5e-3, 2e-3, 1e-3, 5e-4, 2e-4, 1e-4], tol_ref=1e-5,
    grids=[32, 48, 64, 96, 128, 192], grid_ref=256,
    march_steps=[4.0, 2.0, 1.0, 0.5, 0.25], march_ref=0.1,
    size=None, frames=5, columns=64,
)
# --quick (tests): a 1.6 x 1.6 cm cut, 0.04 s, three values per knob, 160 x 90 frames.
QUICK = dict(
    shrink=0.32, settle=0.05, sim_time=0.04,
    dts=[4e-3, 1e-3], dt_ref=2.5e-4,
    tols=[2e-2, 5e-4], tol_ref=1e-5,
    grids=[24, 48], grid_ref=96,
    march_steps=[4.0, 2.0, 1.0], march_ref=0.25,
    size=(160, 90), frames=1, columns=32,
)
INTERIOR_FRACTION = 0.85  # of the full-support neighbour count: particles at least ~h/3 inside
WARM_STEPS = 2  # the first steps of a new Simulation compile its kernels: not timed
CHANGED_PIXEL = 8  # a pixel "changed" if a channel differs by more than this (of 255)

COLUMNS = [
    "knob", "value", "is_default", "is_reference", "error", "error_name", "cost", "cost_unit",
    "density_error", "density_error_diff", "level_um", "surface_rms_um", "position_median_dx", "dt_mean", "steps",
    "iterations_per_step", "image_rmse", "changed_pixels", "height_rms_um", "n",
]

ERROR_NAMES = {
    "max_dt": "|density error - the reference run's| (density error: mean |rho/rho0 - 1| of interior particles)",
    "max_density_error": "|density error - the reference run's| (density error: mean |rho/rho0 - 1| of interior particles)",
    "magnetization.every": "mean relative RMS error of H (against a fresh solve)",
    "magnetization.method": "relative RMS error of H after the solve",
    "grid": "image RMSE (0..255)",
    "grid_no_spikes": "image RMSE (0..255)",
    "march_step": "image RMSE (0..255)",
}


# --------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------
def small_scene_dict(scene, shrink):
    """The preset with its container and fluid blocks cut to ``shrink`` of their width in x and y
    (depth, spacing, materials, solver kept); magnets (and keyframes) moved with the cut."""
    d = scene.to_dict()
    sx, sy, sz = d["container"]["size"]
    d["container"]["size"] = [sx * shrink, sy * shrink, sz]

    def xy(p):
        return [p[0] * shrink, p[1] * shrink, p[2]]

    for b in d["fluid"]:
        b["min"], b["max"] = xy(b["min"]), xy(b["max"])
    for m in d.get("magnets") or []:
        m["position"] = xy(m["position"])
        for k in m.get("keyframes") or []:
            if k.get("position") is not None:
                k["position"] = xy(k["position"])
    d.pop("render", None)
    d.pop("output", None)
    return d


SPH_START = 0.75  # of the strongest keyframe's time: the magnet three quarters up its path


def strongest_keyframe(scene):
    """Time of the magnet keyframe with the strongest applied field at the top centre of the pool
    (the magnet at its closest; the earliest of equals), 0 without keyframes."""
    import numpy as np

    from ..engine.magnets import external_field
    from ..scene.animation import magnet_states

    times = sorted({k.t for m in (scene.magnets or ()) for k in (m.keyframes or ())})
    if not times:
        return 0.0
    lo = np.min([b.min for b in scene.fluid], axis=0)
    hi = np.max([b.max for b in scene.fluid], axis=0)
    top = np.array([[0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2]]])
    strength = [float(np.linalg.norm(external_field(magnet_states(scene.magnets, t), top))) for t in times]
    best = max(strength)
    return next(t for t, h in zip(times, strength) if h >= best * (1.0 - 1e-9))


def start_time(scene):
    """Start of the SPH runs: the field is on, but not yet so strong that the Kelvin acceleration
    limit (0.25 sqrt(h / a_max)) cuts every step below the preset's max_dt (at the strongest keyframe of
    the default preset it gives ~1.4 ms < 2 ms and the time-step knob would do nothing)."""
    return SPH_START * strongest_keyframe(scene)


def _with_solver(d, **changes):
    import copy

    d = copy.deepcopy(d)
    d["solver"] = dict(d["solver"], **changes)
    return d


# --------------------------------------------------------------------------------------
# SPH measures
# --------------------------------------------------------------------------------------
def interior_mask(x_fluid, h, size, spacing, fraction=INTERIOR_FRACTION):
    """Fluid particles with at least ``fraction`` of the full-support neighbour count (fluid within
    h, plus the walls as the neighbours their image gives, as the DFSPH solver counts them; the full
    count is the 90th percentile, a particle deep in the pool)."""
    import numpy as np

    from ..engine.pressure_dfsph import WALL_NEIGHBOURS
    from ..engine.walls import wall_density_np

    counts = WALL_NEIGHBOURS * wall_density_np(x_fluid, size, h, spacing)
    for i in range(0, len(x_fluid), 256):  # blocks: 256 x N distances at a time
        d2 = ((x_fluid[i:i + 256, None, :] - x_fluid[None, :, :]) ** 2).sum(-1)
        counts[i:i + 256] += (d2 < h * h).sum(1)
    full = np.percentile(counts, 90)
    return counts >= fraction * full


def density_error(rho_over_rho0, mask):
    import numpy as np

    r = np.asarray(rho_over_rho0, float)[mask]
    return float(np.mean(np.abs(r - 1.0))) if len(r) else math.nan


def column_heights(x, size, cell):
    """Top particle height per xy column of width ``cell`` (nan for an empty column)."""
    import numpy as np

    nx, ny = max(1, int(size[0] / cell)), max(1, int(size[1] / cell))
    ix = np.clip((x[:, 0] / size[0] * nx).astype(int), 0, nx - 1)
    iy = np.clip((x[:, 1] / size[1] * ny).astype(int), 0, ny - 1)
    top = np.full(nx * ny, -np.inf)
    np.maximum.at(top, ix * ny + iy, x[:, 2])
    top[~np.isfinite(top)] = np.nan
    return top


STATE_FIELDS = ("x", "v", "k", "kv")  # positions, velocities, DFSPH warm starts


def settle(scene_dict, t0, seconds, arch):
    """Run the scene with its own settings from the lattice at t0 for ``seconds`` (the lattice's
    collapse is a transient at ~0.4 m/s no knob should be judged on); the state to start from."""
    from ..engine.simulation import Simulation
    from ..scene import load_preset

    sim = Simulation(load_preset(scene_dict), arch=arch)
    sim.time = t0
    sim.advance(seconds)
    snap = {f: getattr(sim.p, f).to_numpy() for f in STATE_FIELDS}
    snap.update(time=sim.time, dt=sim.dt, max_speed=float(sim.stats.max_speed),
                warm_dt=getattr(sim.pressure, "warm_dt", lambda: None)())
    return snap


def run_sph(scene_dict, dt, sim_time, snap, arch):
    """Simulate ``sim_time`` seconds with steps of at most ``dt`` from the settled state ``snap``.
    Returns the final state and cost (wall s per simulated s, compile steps excluded)."""
    import numpy as np

    from ..engine.simulation import Simulation
    from ..scene import load_preset

    scene = load_preset(scene_dict)
    sim = Simulation(scene, arch=arch)
    for f in STATE_FIELDS:
        getattr(sim.p, f).from_numpy(snap[f])
    sim.time, sim.dt = snap["time"], min(snap["dt"], dt)
    if snap.get("warm_dt") is not None:
        sim.pressure.set_warm_dt(snap["warm_dt"])  # k and kv were solved at these steps
    end = sim.time + sim_time
    timed_wall, timed_sim, its, dts = 0.0, 0.0, [], []
    while sim.time < end - 1e-9:
        t = time.perf_counter()
        step = sim.step(max_dt=min(dt, end - sim.time))
        wall = time.perf_counter() - t
        if sim.steps > WARM_STEPS:
            timed_wall += wall
            timed_sim += step
        its.append(sim.stats.density_iterations)
        dts.append(step)
    x = sim.positions().astype(float)
    rho = sim.densities()[: sim.n] / scene.material.rest_density
    mask = interior_mask(x, sim.h, sim.size, sim.p.spacing)
    return dict(x=x, rho=rho, mask=mask, n=sim.n, steps=sim.steps, dt_mean=float(np.mean(dts)),
                iterations=float(np.mean(its)), cost=timed_wall / max(timed_sim, 1e-12),
                density_error=density_error(rho, mask), spacing=float(scene.particles.spacing),
                size=np.asarray(scene.container.size, float))


def compare_sph(run, ref):
    import numpy as np

    dx = run["spacing"]
    # median, not RMS: a few spray particles take other paths and would dominate an RMS
    pos = float(np.median(np.sqrt(((run["x"] - ref["x"]) ** 2).sum(1)))) / dx
    ha = column_heights(run["x"], run["size"], 2 * dx)
    hb = column_heights(ref["x"], ref["size"], 2 * dx)
    ok = np.isfinite(ha) & np.isfinite(hb)
    surf = float(np.sqrt(np.mean((ha[ok] - hb[ok]) ** 2))) * 1e6 if ok.any() else math.nan
    # the pool's level: its centre-of-mass height (a compressed pool sits lower; a spray particle
    # moves it by only dz / N, unlike the mean of the column tops)
    level = abs(float(np.mean(run["x"][:, 2]) - np.mean(ref["x"][:, 2]))) * 1e6
    return dict(position_median_dx=pos, surface_rms_um=surf, level_um=level,
                density_error_diff=abs(run["density_error"] - ref["density_error"]))


def sph_study(base, knob, values, ref_value, default, cfg, snap, arch, log):
    """Rows for one SPH knob (``max_dt`` or ``max_density_error``)."""
    def scene_for(v):
        if knob == "max_dt":
            return _with_solver(base, max_dt=v), v
        return _with_solver(base, max_density_error=v), base["solver"]["max_dt"]

    d, dt = scene_for(ref_value)
    ref = run_sph(d, dt, cfg["sim_time"], snap, arch)
    log(f"  {knob} = {ref_value:g} (reference): {ref['steps']} steps, {ref['cost']:.2f} s per simulated s")
    rows = [_sph_row(knob, ref_value, default, True, ref, dict(position_median_dx=0.0, surface_rms_um=0.0, level_um=0.0,
                                                                 density_error_diff=0.0))]
    for v in values:
        d, dt = scene_for(v)
        r = run_sph(d, dt, cfg["sim_time"], snap, arch)
        c = compare_sph(r, ref)
        rows.append(_sph_row(knob, v, default, False, r, c))
        log(f"  {knob} = {v:g}: density error {r['density_error']:.3g}, level {c['level_um']:.3g} um, "
            f"position {c['position_median_dx']:.3g} dx, "
            f"{r['cost']:.2f} s per simulated s, {r['iterations']:.1f} its/step")
    return rows


def _sph_row(knob, value, default, is_ref, r, c):
    return dict(knob=knob, value=value, is_default=int(math.isclose(value, default, rel_tol=1e-9)),
                is_reference=int(is_ref), error=c["density_error_diff"], error_name=ERROR_NAMES[knob],
                cost=r["cost"], cost_unit="wall s per simulated s", density_error=r["density_error"],
                density_error_diff=c["density_error_diff"], position_median_dx=c["position_median_dx"],
                surface_rms_um=c["surface_rms_um"], level_um=c["level_um"], dt_mean=r["dt_mean"], steps=r["steps"],
                iterations_per_step=r["iterations"], n=r["n"])


# --------------------------------------------------------------------------------------
# render measures
# --------------------------------------------------------------------------------------
def render_state(scene, arch, log):
    """Particle positions and H of the full preset: its lattice, 3 steps with the magnet at its
    strongest keyframe (t0) so that the field is on and spikes appear."""
    from ..engine.simulation import Simulation

    sim = Simulation(scene, arch=arch)
    sim.time = strongest_keyframe(scene)
    for _ in range(3):
        sim.step()
    log(f"  render state: {sim.n} particles at t = {sim.time:.3f} s")
    return sim.positions(), sim.magnetic_field(), sim.n


def make_renderer(scene, n, size, **changes):
    from ..render.renderer import Renderer
    from ..run.pipeline import render_settings
    from ..spikes import spike_model
    from ..scene import with_changes

    cfg = render_settings(scene, *(size or (None, None)))
    cfg = with_changes(cfg, **changes)
    g = float(sum(v * v for v in scene.solver.gravity)) ** 0.5 or 9.81
    model = spike_model(scene.material, scene.spikes, g) if scene.magnets else None
    return Renderer(cfg, scene.container.size, n, model, particle_spacing=scene.particles.spacing)


SPIKE_DT = 10.0  # s: >> spikes.time_constant, one frame brings the spikes to their steady height


def timed_frames(r, x, H, frames):
    """Render once (compile, not timed), then ``frames`` times; the image and the median ms per frame."""
    import numpy as np

    img = r.render_numpy(x, H, dt=SPIKE_DT)
    ms = []
    for _ in range(frames):
        t = time.perf_counter()
        img = r.render_numpy(x, H, dt=SPIKE_DT)
        ms.append(1e3 * (time.perf_counter() - t))
    return img, float(np.median(ms))


def height_map(r, size, columns, z_max, dz):
    """Top of the rendered surface (F = 0, spikes included) over a columns x columns xy grid (m)."""
    import numpy as np

    xs = (np.arange(columns) + 0.5) / columns * size[0]
    ys = (np.arange(columns) + 0.5) / columns * size[1]
    zs = np.arange(0.0, z_max, dz)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    F = r.field_at(np.stack([X, Y, Z], -1).reshape(-1, 3)).reshape(columns, columns, len(zs))
    inside = F > 0
    any_in = inside.any(-1)
    top = len(zs) - 1 - np.argmax(inside[..., ::-1], axis=-1)  # last inside sample
    top = np.minimum(top, len(zs) - 2)
    f0 = np.take_along_axis(F, top[..., None], -1)[..., 0]
    f1 = np.take_along_axis(F, (top + 1)[..., None], -1)[..., 0]
    frac = np.clip(f0 / np.where(f0 - f1 != 0, f0 - f1, 1.0), 0.0, 1.0)
    return np.where(any_in, zs[top] + frac * dz, 0.0)


def image_diff(a, b):
    import numpy as np

    a, b = a.astype(float), b.astype(float)
    return float(np.sqrt(np.mean((a - b) ** 2))), float((np.abs(a - b).max(-1) > CHANGED_PIXEL).mean())


def render_study(scene, cfg, arch, log, image_dir=None):
    """Rows of the grid and march-step knobs, on one particle state of the full preset."""
    import numpy as np

    x, H, n = render_state(scene, arch, log)
    size = np.asarray(scene.container.size, float)
    depth = max(b.max[2] for b in scene.fluid)
    rcfg = scene.render
    g_def, m_def = int(rcfg.grid), float(rcfg.march_step)
    rows = []
    # grid: the reference first (its height map needs its own renderer, kept while the others run)
    ref_r = make_renderer(scene, n, cfg["size"], grid=cfg["grid_ref"])
    ref_img, ref_ms = timed_frames(ref_r, x, H, cfg["frames"])
    z_max = min(size[2], depth + 4.0 * max(ref_r.spike_grid.max_height, scene.particles.spacing))
    dz = 0.02 * scene.particles.spacing
    ref_h = height_map(ref_r, size, cfg["columns"], z_max, dz)
    spike_height = float(ref_r.spike_grid.max_height)
    # the same frames without the field: the spikes decay in one frame (dt >> time_constant), so the
    # smooth surface from the particles is measured on its own, with the same renderer
    ref_img0, ref_ms0 = timed_frames(ref_r, x, None, cfg["frames"])
    ref_h0 = height_map(ref_r, size, cfg["columns"], z_max, dz)
    rows.append(dict(knob="grid", value=cfg["grid_ref"], is_default=int(cfg["grid_ref"] == g_def), is_reference=1,
                     error=0.0, error_name=ERROR_NAMES["grid"], cost=ref_ms, cost_unit="ms per frame",
                     image_rmse=0.0, changed_pixels=0.0, height_rms_um=0.0, n=n))
    rows.append(dict(knob="grid_no_spikes", value=cfg["grid_ref"], is_default=int(cfg["grid_ref"] == g_def),
                     is_reference=1, error=0.0, error_name=ERROR_NAMES["grid"], cost=ref_ms0, cost_unit="ms per frame",
                     image_rmse=0.0, changed_pixels=0.0, height_rms_um=0.0, n=n))
    log(f"  grid = {cfg['grid_ref']} (reference): {ref_ms:.0f} ms per frame, spike height {spike_height * 1e3:.2f} mm")
    images = {("grid", cfg["grid_ref"]): ref_img}
    march_r = None
    for g in cfg["grids"]:
        r = make_renderer(scene, n, cfg["size"], grid=g)
        img, ms = timed_frames(r, x, H, cfg["frames"])
        rmse, changed = image_diff(img, ref_img)
        hgt = float(np.sqrt(np.mean((height_map(r, size, cfg["columns"], z_max, dz) - ref_h) ** 2))) * 1e6
        rows.append(dict(knob="grid", value=g, is_default=int(g == g_def), is_reference=0, error=rmse,
                         error_name=ERROR_NAMES["grid"], cost=ms, cost_unit="ms per frame", image_rmse=rmse,
                         changed_pixels=changed, height_rms_um=hgt, n=n))
        images[("grid", g)] = img
        log(f"  grid = {g}: image RMSE {rmse:.2f}, changed pixels {100 * changed:.2f} %, height RMS {hgt:.0f} um, {ms:.0f} ms")
        img0, ms0 = timed_frames(r, x, None, cfg["frames"])
        rmse0, changed0 = image_diff(img0, ref_img0)
        hgt0 = float(np.sqrt(np.mean((height_map(r, size, cfg["columns"], z_max, dz) - ref_h0) ** 2))) * 1e6
        rows.append(dict(knob="grid_no_spikes", value=g, is_default=int(g == g_def), is_reference=0, error=rmse0,
                         error_name=ERROR_NAMES["grid"], cost=ms0, cost_unit="ms per frame", image_rmse=rmse0,
                         changed_pixels=changed0, height_rms_um=hgt0, n=n))
        log(f"    without spikes: image RMSE {rmse0:.2f}, changed pixels {100 * changed0:.2f} %, height RMS {hgt0:.0f} um, {ms0:.0f} ms")
        if g == g_def or (march_r is None and g == cfg["grids"][-1]):
            march_r = r
    del ref_r
    if march_r is None:
        march_r = make_renderer(scene, n, cfg["size"], grid=g_def)
    from ..scene import with_changes

    base_cfg = march_r.cfg
    grid_used = int(base_cfg.grid)
    march_r.cfg = with_changes(base_cfg, march_step=cfg["march_ref"])
    mref_img, mref_ms = timed_frames(march_r, x, H, cfg["frames"])
    rows.append(dict(knob="march_step", value=cfg["march_ref"], is_default=int(math.isclose(cfg["march_ref"], m_def)),
                     is_reference=1, error=0.0, error_name=ERROR_NAMES["march_step"], cost=mref_ms,
                     cost_unit="ms per frame", image_rmse=0.0, changed_pixels=0.0, n=n))
    log(f"  march_step = {cfg['march_ref']:g} (reference, grid {grid_used}): {mref_ms:.0f} ms per frame")
    for m in cfg["march_steps"]:
        march_r.cfg = with_changes(base_cfg, march_step=m)
        img, ms = timed_frames(march_r, x, H, cfg["frames"])
        rmse, changed = image_diff(img, mref_img)
        rows.append(dict(knob="march_step", value=m, is_default=int(math.isclose(m, m_def)), is_reference=0,
                         error=rmse, error_name=ERROR_NAMES["march_step"], cost=ms, cost_unit="ms per frame",
                         image_rmse=rmse, changed_pixels=changed, n=n))
        images[("march_step", m)] = img
        log(f"  march_step = {m:g}: image RMSE {rmse:.3f}, changed pixels {100 * changed:.3f} %, {ms:.0f} ms")
    march_r.cfg = base_cfg
    if image_dir is not None:
        import imageio.v2 as iio

        iio.imwrite(Path(image_dir) / "frame_reference.png", ref_img)
    meta = dict(n=n, width=int(ref_img.shape[1]), height=int(ref_img.shape[0]), spike_height=spike_height,
                march_grid=grid_used, columns=cfg["columns"], dz=dz)
    return rows, meta


# --------------------------------------------------------------------------------------
# magnetization (from its own report)
# --------------------------------------------------------------------------------------
def _f(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def read_magnetization_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def small_magnetization_rows(scene, log):
    """The magnetization report's two studies, small (used only when its CSV is missing)."""
    from . import magnetization as mag

    scene, _ = mag.with_magnet(scene)
    chi = float(scene.material.susceptibility)
    conv, _ = mag.convergence_study(scene, [1200], [chi], 20, 0, log)
    every, _, _ = mag.every_study(scene, [1, 2, 4, 8, 16], 16, log)
    return conv + every


def magnetization_summary(rows, scene):
    """(every-k rows, method rows, curves): every-k at the preset's method, methods at the smallest N
    and the preset's chi; curves: method -> (seconds, rmse) per iteration."""
    import numpy as np

    mz = scene.magnetization
    every_def = int(mz.every)
    chi = float(scene.material.susceptibility)
    from .magnetization import FOLLOW

    # the magnetics stage keeps H - H_ext between solves and adds the current H_ext (since commit
    # 21d6f9b): the report's FOLLOW rows are that behaviour; older CSVs have only the kept-H rows
    ev = [r for r in rows if r["study"] == "every" and r["method"] == FOLLOW]
    if not ev:
        ev = [r for r in rows if r["study"] == "every" and r["method"] == mz.method]
    out_every = []
    ks = sorted({int(_f(r["every"])) for r in ev})
    n_every = int(_f(ev[0]["n"])) if ev else 0
    for k in ks:
        rk = [r for r in ev if int(_f(r["every"])) == k]
        e = np.array([_f(r["rmse"]) for r in rk])
        s = np.array([_f(r["seconds"]) for r in rk])
        out_every.append(dict(knob="magnetization.every", value=k, is_default=int(k == every_def),
                              is_reference=0, error=float(e.mean()), error_name=ERROR_NAMES["magnetization.every"],
                              cost=1e3 * float(s.mean()), cost_unit="wall ms per SPH step", n=n_every,
                              iterations_per_step=float(np.mean([_f(r["iteration"]) for r in rk]))))
    conv = [r for r in rows if r["study"] == "convergence" and math.isclose(_f(r["chi"]), chi)]
    ns = sorted({int(_f(r["n"])) for r in conv})
    curves, out_m = {}, []
    if ns:
        n0 = ns[0]
        for r in conv:
            if int(_f(r["n"])) == n0:
                curves.setdefault(r["method"], []).append((_f(r["seconds"]), _f(r["rmse"])))
        for m, c in curves.items():
            c.sort()
            out_m.append(dict(knob="magnetization.method", value=m, is_default=int(m == mz.method), is_reference=0,
                              error=c[-1][1], error_name=ERROR_NAMES["magnetization.method"], cost=c[-1][0],
                              cost_unit="wall s per solve", n=n0, iterations_per_step=len(c) - 1))
    return out_every, out_m, curves


# --------------------------------------------------------------------------------------
# knee
# --------------------------------------------------------------------------------------
# errors below which a knob's error does not matter: an image RMSE of 1 of 255 is below what an
# 8-bit, H.264-compressed frame shows (quantisation alone is ~0.3 RMSE); None: no such level
GOOD_ENOUGH = {"grid": 1.0, "grid_no_spikes": 1.0, "march_step": 1.0}


KNEE_FACTOR = 1.5  # "the error stops dropping much": within this factor of the best swept error


def knee(rows, good_enough=None):
    """The knee of an error-cost curve ordered from coarse to fine: the coarsest value whose error
    is within KNEE_FACTOR of the smallest error of the swept (non-reference) values: refining
    further buys at most that factor while the cost keeps rising. With ``good_enough``: the coarser
    of that and the coarsest value with error <= good_enough (below what matters).
    Also returns the elasticities -dlog(error)/dlog(cost) of successive refinements (cost ratios
    floored at 5 % against timing noise), for the tables: > 1 means a refinement cut the error by a
    larger factor than it raised the cost."""
    pts = [r for r in rows if not r["is_reference"]]
    el = []
    for a, b in zip(pts, pts[1:]):
        de = math.log(max(a["error"], 1e-12) / max(b["error"], 1e-12))
        dc = max(math.log(max(b["cost"], 1e-12) / max(a["cost"], 1e-12)), math.log(1.05))
        el.append(de / dc)
    if not pts:
        return None, el
    best = min(r["error"] for r in pts)
    k = next(r for r in pts if r["error"] <= KNEE_FACTOR * best)
    if good_enough is not None:
        ok = [i for i, r in enumerate(pts) if r["error"] <= good_enough]
        if ok and ok[0] < pts.index(k):
            k = pts[ok[0]]
    return k, el


# --------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------
_fmt = tables.cell


def write_csv(path, rows):
    tables.write_csv(path, rows, COLUMNS)


def _plot_curve(ax, rows, label_fmt, xlabel, ylabel, err_key="error", title=None):
    pts = [r for r in rows if not r["is_reference"] and r.get(err_key) is not None and r[err_key] > 0]
    ax.plot([r["cost"] for r in pts], [r[err_key] for r in pts], "o-", color="C0", ms=4)
    for r in pts:
        ax.annotate(label_fmt(r["value"]), (r["cost"], r[err_key]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    d = [r for r in pts if r["is_default"]]
    if d:
        ax.plot([d[0]["cost"]], [d[0][err_key]], "*", color="red", ms=14, label="preset default", zorder=5)
        ax.legend(fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)


def plot_sph(path, rows, knob, label_fmt, plt):
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.6))
    _plot_curve(axs[0], rows, label_fmt, "wall s per simulated s", "mean |rho/rho0 - 1| (interior)",
                "density_error", "density error")
    ref = [r for r in rows if r["is_reference"]]
    if ref:
        axs[0].axhline(ref[0]["density_error"], color="gray", ls="--", label=f"reference ({label_fmt(ref[0]['value'])})")
        axs[0].legend(fontsize=7)
    _plot_curve(axs[1], rows, label_fmt, "wall s per simulated s", "|centre-of-mass height - reference| [um]",
                "level_um", "pool level vs reference")
    _plot_curve(axs[2], rows, label_fmt, "wall s per simulated s", "median position diff [spacings]",
                "position_median_dx", "particle positions vs reference")
    fig.suptitle(f"solver.{knob}: error against run time", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_render(path, rows, knob, plt, no_spikes=None):
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    fmt = (lambda v: f"{int(v)}") if knob == "grid" else (lambda v: f"{v:g}")
    _plot_curve(axs[0], rows, fmt, "ms per frame", "image RMSE (0..255)", "image_rmse", "image vs reference")
    if knob == "grid":
        _plot_curve(axs[1], rows, fmt, "ms per frame", "surface height RMS diff [um]", "height_rms_um",
                    "rendered surface vs reference")
        if no_spikes:
            for ax, key in ((axs[0], "image_rmse"), (axs[1], "height_rms_um")):
                pts = [r for r in no_spikes if not r["is_reference"] and r[key] > 0]
                ax.plot([r["cost"] for r in pts], [r[key] for r in pts], "s--", color="C2", ms=4, label="without spikes")
                d = [r for r in pts if r["is_default"]]
                if d:
                    ax.plot([d[0]["cost"]], [d[0][key]], "*", color="red", ms=14, zorder=5)
                ax.legend(fontsize=7)
    else:
        pts = [r for r in rows if not r["is_reference"]]
        ax = axs[1]
        ax.plot([r["value"] for r in pts], [r["cost"] for r in pts], "o-", ms=4)
        d = [r for r in pts if r["is_default"]]
        if d:
            ax.plot([d[0]["value"]], [d[0]["cost"]], "*", color="red", ms=14, label="preset default")
            ax.legend(fontsize=7)
        ax.set_xscale("log")
        ax.set_xlabel("march_step [grid cells]")
        ax.set_ylabel("ms per frame")
        ax.set_title("cost", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"render.{knob}: error against run time", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_magnetization(path, every_rows, method_rows, curves, tol, plt):
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    ax = axs[0]
    for m, c in curves.items():
        s = [max(p[0], 1e-4) for p in c]
        ax.plot(s, [max(p[1], 1e-9) for p in c], "o-", ms=3, label=m)
    d = [r for r in method_rows if r["is_default"]]
    if d:
        ax.plot([d[0]["cost"]], [max(d[0]["error"], 1e-9)], "*", color="red", ms=14, label="preset method (final)", zorder=5)
    ax.axhline(tol, color="gray", ls=":", label=f"preset tol {tol:g}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall s (one solve, cold unless 'warm')")
    ax.set_ylabel("relative RMS error of H")
    n = method_rows[0]["n"] if method_rows else ""
    ax.set_title(f"methods, N = {n}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)
    if every_rows:
        _plot_curve(axs[1], every_rows, lambda v: f"k={int(v)}", "wall ms per SPH step", "mean relative RMS error of H",
                    "error", f"re-solve every k-th step, N = {every_rows[0]['n']}")
        r1 = [r for r in every_rows if r["value"] == 1]
        if r1:
            axs[1].plot([r1[0]["cost"]], [r1[0]["error"]], "s", color="C0")
            axs[1].annotate("k=1", (r1[0]["cost"], r1[0]["error"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    fig.suptitle("magnetization: error against run time (from docs/magnetization)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _table(rows, cols, heads):
    L = ["| " + " | ".join(heads) + " |", "|" + "---:|" * len(heads)]
    for r in rows:
        cells = []
        for c in cols:
            v = c(r) if callable(c) else r.get(c)
            cells.append(v if isinstance(v, str) else _fmt(v) if not isinstance(v, float) else f"{v:.3g}")
        L.append("| " + " | ".join(cells) + " |")
    return L


def _mark(r):
    return ("**" if r["is_default"] else "") + (f"{r['value']:g}" if isinstance(r["value"], (int, float)) else str(r["value"])) + \
        (" (preset)" if r["is_default"] else "") + ("**" if r["is_default"] else "") + (" ref" if r["is_reference"] else "")


KEEP_WITHIN = 1.25  # a knee that saves less than this factor of cost over the default: within timing noise, keep


def _verdict(rows, name, fmt, unit_hint=""):
    k, el = knee(rows, GOOD_ENOUGH.get(rows[0]["knob"]) if rows else None)
    default = [r for r in rows if r["is_default"] and not r["is_reference"]]
    els = ", ".join(f"{e:.2f}" for e in el)
    if k is None:
        return [f"- `{name}`: no points."]
    kv = fmt(k["value"])
    pts = [r for r in rows if not r["is_reference"]]
    line = f"- `{name}`: elasticities of successive refinements (coarse -> fine) {els}; "
    if k is pts[-1] and len(pts) > 2:
        line += (f"**no knee in the swept range**: the error still falls by more than 1.5x down to {kv}.")
        if default:
            dv = default[0]
            line += (f" The preset default {fmt(dv['value'])} has error {dv['error']:.3g} at {dv['cost']:.3g} "
                     f"{dv['cost_unit']}: choose by the error that is acceptable (see the table).")
        return [line]
    line += f"knee at **{kv}** (error {k['error']:.3g}, cost {k['cost']:.3g} {k['cost_unit']})."
    if default:
        dv = default[0]
        if dv is k:
            line += f" The preset default {fmt(dv['value'])} **sits at the knee**."
        else:
            coarser = pts.index(dv) < pts.index(k)
            line += (f" The preset default {fmt(dv['value'])} (error {dv['error']:.3g}, cost {dv['cost']:.3g}) is "
                     f"{'coarser than' if coarser else 'finer than'} the knee")
            if not coarser and dv["cost"] <= KEEP_WITHIN * k["cost"]:
                line += (f", but the knee saves less than {100 * (KEEP_WITHIN - 1):.0f} % of the cost (within the timing "
                         "noise): keep it.")
            else:
                line += f": recommend {kv}{unit_hint}."
    return [line]


SPH_HEADS = ["max_dt [s]", "mean dt [s]", "steps", "density err", "|diff| to ref", "level diff [um]",
             "column top RMS [um]", "median position diff [dx]", "DFSPH its/step", "wall s / sim s"]


def write_markdown(path, cmd, preset, meta, dt_rows, tol_rows, ev_rows, m_rows, grid_rows, grid0_rows, march_rows, elapsed,
                   mag_source, notes):
    L = [f"# Accuracy report: error against run time per knob ({preset})", "", "Regenerate with:", "", "```", cmd,
         "```", "", f"Machine: {meta['machine']}; shared with other jobs, so times carry ~20 % noise. "
         f"Whole report: {elapsed / 60:.1f} min.", ""]
    L += ["## Scenes", "",
          f"- **SPH knobs (1, 2)**: the preset's pool cut to {meta['shrink']:g} of its width in x and y "
          f"({meta['sph_size']}), same spacing ({meta['spacing'] * 1e3:g} mm), depth, material and solver: "
          f"N = {meta['sph_n']} particles. Start: the seeded lattice at t = {meta['t0']:g} s ({SPH_START:g} of the "
          f"last keyframe: the magnet, moved with the cut, is on its way up; at the last keyframe the Kelvin "
          f"acceleration limit alone cuts dt below 2 ms). It first settles {meta['settle']:g} s with the preset's "
          f"settings (the lattice's collapse; max speed then {meta['settle_speed']:.3f} m/s), and every run starts "
          f"from that state; {meta['sim_time']:g} s simulated. Fixed step: "
          "`solver.max_dt = dt` and `step(max_dt=dt)` (the CFL/acceleration/capillary limits may still cut it: "
          "`dt_mean` is the step taken). Primary error: the density error mean |rho/rho0 - 1| of interior "
          "particles (>= 85 % of a full support's neighbour count, walls included: the free surface's deficit is no "
          "solver error) at the end, minus the reference run's (|diff| to ref). Also against the reference (same start, particle i "
          "with particle i): level diff = |centre-of-mass height - reference's| (a compressed pool sits lower), column "
          "top RMS (top particle per column 2 spacings wide: spray counts), and the median particle position "
          "difference. Runs are bit-reproducible (a rerun gives 0), but particle-level differences grow quickly in "
          "this flow: any perturbation gives a few tenths of a spacing after 0.1 s, so the position "
          "difference has a floor well above the discretisation error; the density error and the level converge.",
          f"- **Render knobs (4, 5)**: the full preset (N = {meta['render_n']}), its lattice after 3 steps with the magnet "
          f"at its last keyframe (t = {meta['t_render']:g} s), rendered at {meta['width']} x {meta['height']} with the spikes at their steady "
          f"height (one frame with dt = {SPIKE_DT:g} s >> spikes.time_constant; spike height {meta['spike_height'] * 1e3:.2f} mm). "
          f"Time per frame: median of {meta['frames']} frames after a compile frame. Height: the rendered surface's "
          f"top (F = 0, spikes included) on a {meta['columns']} x {meta['columns']} xy grid, z sampled every "
          f"{meta['dz'] * 1e6:.0f} um.",
          f"- **Magnetization (3)**: {mag_source}", ""]
    L += ["Knee rule (applied to the primary error, ordered coarse -> fine): the knee is the coarsest value whose error "
          "is within a factor 1.5 of the smallest error of the swept values (further refinement buys at most that "
          "while the cost keeps rising); where that is the finest value swept there is no knee in the range. The "
          "elasticities -dlog(error)/dlog(cost) of successive refinements are listed too (> 1: the refinement cut the "
          "error by a larger factor than it raised the cost; cost ratios floored at 5 % against timing noise). For the render "
          "knobs an image RMSE <= 1 (of 255) counts as invisible (8-bit quantisation alone is ~0.3): the knee is then "
          "the coarser of the rule's and the coarsest value below that.", ""]

    L += ["## 1. Time step `solver.max_dt`", "", f"Primary error: {ERROR_NAMES['max_dt']}.", ""]
    L += _table(dt_rows, [_mark, "dt_mean", "steps", "density_error", "density_error_diff", "level_um",
                          "surface_rms_um", "position_median_dx", "iterations_per_step", "cost"], SPH_HEADS)
    L += ["", "![time step](accuracy_dt.png)", ""]
    L += _verdict(dt_rows, "solver.max_dt", lambda v: f"{v:g} s")
    L += notes.get("dt", []) + [""]
    L += ["## 2. Pressure-solver tolerance `solver.max_density_error`", "",
          f"Fixed step {meta['tol_dt']:g} s (the preset's max_dt). Primary error: {ERROR_NAMES['max_density_error']}.", ""]
    L += _table(tol_rows, [_mark, "dt_mean", "steps", "density_error", "density_error_diff", "level_um",
                           "surface_rms_um", "position_median_dx", "iterations_per_step", "cost"],
                ["tolerance"] + SPH_HEADS[1:])
    L += ["", "![tolerance](accuracy_tolerance.png)", ""]
    L += _verdict(tol_rows, "solver.max_density_error", lambda v: f"{v:g}")
    L += notes.get("tol", []) + [""]
    L += ["## 3. Magnetization solver", ""]
    if m_rows:
        L += [f"One solve from cold (warm: from the solution {meta['every']} steps earlier), N = {m_rows[0]['n']}, "
              f"chi = {meta['chi']:g}; error: relative RMS of |H - H_ref|.", ""]
        L += _table(m_rows, [_mark, "iterations_per_step", "error", "cost"],
                    ["method", "iterations", "final error", "wall s"])
    if ev_rows:
        L += ["", f"Re-solve every k-th SPH step (the preset's method, N = {ev_rows[0]['n']}; between solves H - H_ext "
              "of the last solve plus the current H_ext, as the magnetics stage does); error: mean over the "
              "steps of the relative RMS error of that H against a fresh solve; cost: mean wall ms per SPH step "
              "(the magnetization report's k-run, whose kept-H trajectory both variants share).", ""]
        L += _table(ev_rows, [_mark, "iterations_per_step", "error", "cost"],
                    ["every", "solver its / step", "mean error", "ms / step"])
    L += ["", "![magnetization](accuracy_magnetization.png)", ""]
    L += notes.get("magnetization", [])
    if ev_rows:
        L += _verdict(ev_rows, "magnetization.every", lambda v: f"k = {int(v)}")
    L += ["", "## 4. Surface grid `render.grid` (spikes on)", "", f"Reference grid {meta['grid_ref']}. Primary error: image RMSE.", ""]
    L += _table(grid_rows, [_mark, "image_rmse", "changed_pixels", "height_rms_um", "cost"],
                ["grid", "image RMSE", "changed px (fraction)", "surface height RMS [um]", "ms / frame"])
    L += ["", "The same frames without the field (spikes decayed, the smooth surface from the particles alone):", ""]
    L += _table(grid0_rows, [_mark, "image_rmse", "changed_pixels", "height_rms_um", "cost"],
                ["grid", "image RMSE", "changed px (fraction)", "surface height RMS [um]", "ms / frame"])
    L += ["", "![grid](accuracy_grid.png)", "", "The reference frame (grid 256, spikes on):", "",
          "![reference frame](frame_reference.png)", ""]
    L += _verdict(grid_rows, "render.grid", lambda v: f"{int(v)}")
    L += _verdict(grid0_rows, "render.grid (no spikes)", lambda v: f"{int(v)}")
    L += notes.get("grid", [])
    L += ["", "## 5. Ray-march step `render.march_step`", "",
          f"Grid {meta['march_grid']}, reference step {meta['march_ref']:g} cells.", ""]
    L += _table(march_rows, [_mark, "image_rmse", "changed_pixels", "cost"],
                ["march_step", "image RMSE", "changed px (fraction)", "ms / frame"])
    L += ["", "![march step](accuracy_march_step.png)", ""]
    L += _verdict(march_rows, "render.march_step", lambda v: f"{v:g}")
    L += notes.get("march", [])
    L += ["", "## Recommendations", ""] + notes.get("recommendations", ["(see each section's knee line)"]) + [""]
    L += ["## Error budget", "", "The defaults picked from a picture budget (the cheapest value whose rendered 2 s clip "
          "is within 2/255 RMS of the finest value's, interior density error <= 1 %): [budget.md](budget.md), made by "
          "`ferro-art report accuracy --budget`.", ""]
    Path(path).write_text("\n".join(L) + "\n")


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def add_arguments(parser):
    parser.add_argument("preset", nargs="?", default=DEFAULT_PRESET, help=f"preset TOML (default {DEFAULT_PRESET})")
    parser.add_argument("--out", default="docs/accuracy", help="where accuracy.csv/.md and the PNGs go")
    parser.add_argument("--quick", action="store_true", help="a tiny version (< 60 s) for the tests")
    parser.add_argument("--magnetization-csv", default=MAG_CSV,
                        help=f"the magnetization report's CSV to summarise (default {MAG_CSV}; missing: a small run)")
    parser.add_argument("--budget", action="store_true",
                        help="the error-budget study instead (ferro_art/report/budget.py): per knob the cheapest value "
                             "whose rendered 2 s clip is within 2/255 RMS of the finest value's; writes budget.*")


def _slope(xs, ys):
    """Least-squares slope of log y against log x (the order of convergence)."""
    import numpy as np

    ok = [(x, y) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len(ok) < 2:
        return math.nan
    lx, ly = np.log([o[0] for o in ok]), np.log([o[1] for o in ok])
    return float(np.polyfit(lx, ly, 1)[0])


def computed_notes(dt_rows, tol_rows, grid_rows, grid0_rows, march_rows):
    """Findings computed from the numbers (so that a rerun states its own)."""
    notes = {}
    runs = [r for r in dt_rows if not r["is_reference"]]
    p = _slope([r["dt_mean"] for r in runs], [r["density_error"] for r in runs])
    c = _slope([r["dt_mean"] for r in runs], [r["cost"] for r in runs])
    notes["dt"] = [f"- Density error ~ dt^{p:.2f} and cost ~ dt^{c:.2f} over the swept range (fit over the runs): "
                   f"halving dt cuts the density error {2 ** p:.2g}x and raises the cost {2 ** -c:.2g}x. The DFSPH "
                   "tolerance does not bound this error: the solver meets it on its predicted density, the error "
                   "measured at the new positions grows with dt (the prediction is first order in dt)."]
    runs = [r for r in tol_rows if not r["is_reference"]]
    ref = [r for r in tol_rows if r["is_reference"]]
    if ref:
        flat = [r for r in runs if abs(r["density_error"] - ref[0]["density_error"]) <= 0.05 * ref[0]["density_error"]]
        if flat:
            f = max(flat, key=lambda r: r["value"])
            notes["tol"] = [f"- The density error is within 5 % of the reference's ({ref[0]['density_error']:.3g}) from "
                            f"tolerance {f['value']:g} down (its error {f['density_error']:.3g}, "
                            f"{f['iterations_per_step']:.1f} iterations per step against {ref[0]['iterations_per_step']:.1f} "
                            "at the reference): below that the remaining error is the time step's."]
    g = [r for r in grid_rows if not r["is_reference"]]
    g0 = [r for r in grid0_rows if not r["is_reference"]]
    if g and g0:
        notes["grid"] = [f"- With spikes the image error falls from {g[0]['image_rmse']:.3g} (grid {int(g[0]['value'])}) "
                         f"to {g[-1]['image_rmse']:.3g} (grid {int(g[-1]['value'])}); without them from "
                         f"{g0[0]['image_rmse']:.3g} to {g0[-1]['image_rmse']:.3g}. Where the spiked error stays well "
                         "above the smooth one, the difference is the spike mapping itself (its pattern is sampled "
                         "on the grid), not the particle surface."]
    return notes


def _recommendations(dt_rows, tol_rows, ev_rows, grid_rows, grid0_rows, march_rows):
    out = []
    for rows, name, fmt in ((dt_rows, "solver.max_dt", lambda v: f"{v:g}"),
                            (tol_rows, "solver.max_density_error", lambda v: f"{v:g}"),
                            (ev_rows, "magnetization.every", lambda v: f"{int(v)}"),
                            (grid_rows, "render.grid", lambda v: f"{int(v)}"),
                            (grid0_rows, "render.grid (without spikes)", lambda v: f"{int(v)}"),
                            (march_rows, "render.march_step", lambda v: f"{v:g}")):
        if not rows:
            continue
        k, _ = knee(rows, GOOD_ENOUGH.get(rows[0]["knob"]))
        d = [r for r in rows if r["is_default"] and not r["is_reference"]]
        if k is None or not d:
            continue
        pts = [r for r in rows if not r["is_reference"]]
        if d[0] is k:
            out.append(f"- `{name}` = {fmt(k['value'])}: keep (at the knee).")
        elif k is pts[-1] and len(pts) > 2:
            out.append(f"- `{name}` = {fmt(d[0]['value'])}: no knee in the swept range (error {d[0]['error']:.3g} at "
                       f"the default); keep unless that error is too large.")
        elif pts.index(d[0]) > pts.index(k) and d[0]["cost"] <= KEEP_WITHIN * k["cost"]:
            out.append(f"- `{name}` = {fmt(d[0]['value'])}: keep (finer than the knee {fmt(k['value'])}, which would "
                       f"save under {100 * (KEEP_WITHIN - 1):.0f} % of the cost: timing noise).")
        else:
            out.append(f"- `{name}`: default {fmt(d[0]['value'])}, knee {fmt(k['value'])} "
                       f"(error {d[0]['error']:.3g} -> {k['error']:.3g}, cost {d[0]['cost']:.3g} -> {k['cost']:.3g} "
                       f"{k['cost_unit']}).")
    return out


def run(args) -> int:
    import platform
    import sys

    if getattr(args, "budget", False):
        from .budget import run_budget

        return run_budget(args)

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("ferro-art report accuracy: matplotlib is missing; install the 'report' extra", file=sys.stderr)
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
    cfg = QUICK if args.quick else FULL
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(msg, flush=True)

    base = small_scene_dict(scene, cfg["shrink"])
    t0 = start_time(scene)
    log(f"accuracy: {args.preset}, {'quick' if args.quick else 'full'}, arch {arch}")
    snap = settle(base, t0, cfg["settle"], arch)
    log(f"settled {cfg['settle']:g} s from t = {t0:g} s: max speed {snap['max_speed']:.3f} m/s")
    log("1. time step")
    dt_rows = sph_study(base, "max_dt", cfg["dts"], cfg["dt_ref"], float(scene.solver.max_dt), cfg, snap, arch, log)
    log("2. pressure tolerance")
    tol_rows = sph_study(base, "max_density_error", cfg["tols"], cfg["tol_ref"], float(scene.solver.max_density_error),
                         cfg, snap, arch, log)
    log("3. magnetization")
    ev_rows, m_rows, curves = [], [], {}
    mag_path = Path(args.magnetization_csv)
    if scene.magnets and scene.magnetization is not None:
        if mag_path.is_file():
            mrows = read_magnetization_rows(mag_path)
            mag_source = (f"summarised from `{mag_path}` (made by `ferro-art report magnetization`; see "
                          "docs/magnetization/magnetization.md for its set-up); not re-run here.")
        else:
            log(f"  {mag_path} missing: a small run of the magnetization report's studies")
            mrows = small_magnetization_rows(scene, log)
            mag_source = f"`{mag_path}` was missing: a small run of the magnetization report's studies (N ~ 1200, 16 steps)."
        ev_rows, m_rows, curves = magnetization_summary(mrows, scene)
    else:
        mag_source = "the preset has no magnets: no magnetization solver runs."
    log("4./5. render")
    render_rows, rmeta = render_study(scene, cfg, arch, log, image_dir=out)
    grid_rows = [r for r in render_rows if r["knob"] == "grid"]
    grid0_rows = [r for r in render_rows if r["knob"] == "grid_no_spikes"]
    march_rows = [r for r in render_rows if r["knob"] == "march_step"]

    # coarse -> fine order for the knee and tables (reference last)
    def order(rows, key):
        return sorted([r for r in rows if not r["is_reference"]], key=key) + [r for r in rows if r["is_reference"]]

    dt_rows = order(dt_rows, lambda r: -r["value"])
    tol_rows = order(tol_rows, lambda r: -r["value"])
    ev_rows = order(ev_rows, lambda r: -r["value"])
    grid_rows = order(grid_rows, lambda r: r["value"])
    grid0_rows = order(grid0_rows, lambda r: r["value"])
    march_rows = order(march_rows, lambda r: -r["value"])
    all_rows = dt_rows + tol_rows + m_rows + ev_rows + grid_rows + grid0_rows + march_rows
    write_csv(out / "accuracy.csv", all_rows)
    plot_sph(out / "accuracy_dt.png", dt_rows, "max_dt", lambda v: f"{v:g}", plt)
    plot_sph(out / "accuracy_tolerance.png", tol_rows, "max_density_error", lambda v: f"{v:g}", plt)
    plot_magnetization(out / "accuracy_magnetization.png", ev_rows, m_rows, curves,
                       float(scene.magnetization.tol) if scene.magnetization is not None else 1e-4, plt)
    plot_render(out / "accuracy_grid.png", grid_rows, "grid", plt, no_spikes=grid0_rows)
    plot_render(out / "accuracy_march_step.png", march_rows, "march_step", plt)

    parts = ["ferro-art report accuracy", args.preset, "--out", args.out]
    if args.quick:
        parts.append("--quick")
    if getattr(args, "arch", "auto") != "auto":
        parts += ["--arch", args.arch]
    if args.magnetization_csv != MAG_CSV:
        parts += ["--magnetization-csv", args.magnetization_csv]
    sph_size = " x ".join(f"{v * 100:.3g}" for v in base["container"]["size"]) + " cm container"
    meta = dict(machine=f"{platform.machine()} {platform.system()}, Taichi {arch}, {os.cpu_count()} CPU cores",
                shrink=cfg["shrink"], sph_size=sph_size, spacing=float(scene.particles.spacing),
                sph_n=dt_rows[0]["n"], t0=t0, settle=cfg["settle"], settle_speed=snap["max_speed"], t_render=strongest_keyframe(scene), sim_time=cfg["sim_time"], render_n=rmeta["n"], width=rmeta["width"],
                height=rmeta["height"], spike_height=rmeta["spike_height"], frames=cfg["frames"],
                columns=rmeta["columns"], dz=rmeta["dz"], tol_dt=float(scene.solver.max_dt),
                every=int(scene.magnetization.every) if scene.magnetization is not None else 0,
                chi=float(scene.material.susceptibility), grid_ref=cfg["grid_ref"], march_grid=rmeta["march_grid"],
                march_ref=cfg["march_ref"])
    notes = computed_notes(dt_rows, tol_rows, grid_rows, grid0_rows, march_rows)
    notes["recommendations"] = _recommendations(dt_rows, tol_rows, ev_rows, grid_rows, grid0_rows, march_rows)
    write_markdown(out / "accuracy.md", " ".join(parts), args.preset, meta, dt_rows, tol_rows, ev_rows, m_rows,
                   grid_rows, grid0_rows, march_rows, time.perf_counter() - t_all, mag_source, notes)
    log(f"wrote {out}/accuracy.md, accuracy.csv and 5 PNGs in {time.perf_counter() - t_all:.0f} s")
    return 0
