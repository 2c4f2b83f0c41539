"""Stability report: stiff and extreme scenes (presets/stress) run with checks.

Each case is one preset. It is loaded (a value outside the schema is *refused* with the loader's
PresetError, naming the key), then stepped N times with the adaptive time step, checking after every
step:

- no NaN/Inf in positions, velocities, densities (a SimulationError is a clean stop: *failed*);
- no particle outside the container [0, size];
- the health monitor of every run (``ferro_art/engine/health.py``, what ``simulate --strict`` stops
  on): max speed <= max(4 v_ref, 0.5 m/s) with v_ref = sqrt(2 (g H + a_cap L + sigma dA / M)) (free
  fall over the container height H, the Kelvin cap a_cap = kelvin_force_max g over its longest side L,
  the surface energy the free surface can release), KE <= 2 (M g H + M a_cap L + sigma dA) + M (0.5 m/s)^2 / 2,
  and no 10 unconverged magnetization solves in a row;
- without magnets no energy may appear that was not released as potential energy, so
  KE(t) <= PE(0) - PE(t) + sigma * A0 + 0.02 M |g| Lz (A0: initial fluid surface area, the most
  surface energy surface tension can release; 2 % of the potential energy scale for the
  discretisation);
- density error: the mean compression mean(max(rho/rho0 - 1, 0)) over particles with >= 8 fluid
  neighbours (spray and lone particles on a wall are left free by the pressure solver by design) stays below 0.05 after the first
  10 % of the steps, at least 20 (an initially overlapping scene starts compressed), and the brief's
  mean |rho/rho0 - 1| (which counts the free-surface deficit, ~0.1-0.7 for small scenes) is reported.

These bounds are blow-up detectors, for any scene. The per-case bounds of the stress cases, within a
few times what the healthy runs reach, are in tests/test_stability.py.

Nothing heavy is imported at module import time (the CLI lists reports by importing them).
"""
import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

DEFAULT_DIR = "presets/stress"
DEFAULT_STEPS = 400
QUICK_STEPS = 40
COMPRESSION_BOUND = 0.05  # mean positive density error after the start; DFSPH's own tolerance is 5e-4
SETTLE_STEPS = 20  # the compression check starts after 10 % of the steps, at least these (an overlap relaxes in ~10)
ENERGY_DISCRETISATION = 0.02  # of M |g| Lz: SPH energy is not exactly conserved (kernel, clamp)

# What the stress cases showed, printed under the table of the cases present (measured, see the report).
FINDINGS = {
    "viscosity_x1000": "blew up in 15 steps (0.53 m/s in a resting pool) with the old viscosity limit "
    "0.125 h^2/nu: that criterion is for the smoothing length h/2, not the support h. Fixed in "
    "engine/timestep.py (0.125 (h/2)^2 / nu); measured 0.05 h^2/nu still diverged, 0.03 held.",
    "overlapping_blocks": "the initial overlap (rho up to 2 rho0) was corrected by the DFSPH density solve "
    "in one step: max_iterations reached, rho 9.6 rho0 at step 2, a burst at 3.4 m/s with 50x the kinetic "
    "energy gravity released (energy check failed). Fixed in engine/pressure_dfsph.py: the density solve "
    "removes at most 0.2 rho0 of density error per step (MAX_DECOMPRESSION; 0.05/0.1 left clumps, 0.3/0.5 "
    "still burst), so the overlap relaxes over ~10 steps.",
    "wcsph_stiffness_x100": "c = 1400 m/s gives dt = 1.1 us (just above min_dt = 1 us): it runs, but one "
    "simulated second takes ~900,000 steps; with min_dt = 1e-5 it stops with a clean SimulationError (tests).",
    "max_dt_x100": "the requested 0.2 s is never used: the acceleration/CFL limits set dt (<= 4.7 ms).",
}

COLUMNS = [
    "case", "n", "steps", "sim_time", "dt_min", "dt_mean", "dt_max", "dt_limits", "max_speed", "speed_bound",
    "max_ke", "energy_bound", "max_density_error", "max_compression", "wall_s", "status", "reason",
]


@dataclass
class CaseResult:
    case: str
    n: int = 0
    steps: int = 0
    sim_time: float = 0.0
    dt_min: float = math.nan
    dt_mean: float = math.nan
    dt_max: float = math.nan
    dt_limits: str = ""  # which limits set dt, with counts: "cfl:120 max_dt:80"
    max_speed: float = math.nan
    speed_bound: float = math.nan
    max_ke: float = math.nan
    energy_bound: float = math.nan  # the largest allowed KE seen (it moves with the PE released)
    max_density_error: float = math.nan  # max over steps of mean |rho/rho0 - 1|
    max_compression: float = math.nan  # max over steps (after 10 %) of mean max(rho/rho0 - 1, 0)
    wall_s: float = 0.0
    status: str = "ok"  # ok / refused / failed
    reason: str = ""
    requested_max_dt: float = math.nan
    dt_trace: list = field(default_factory=list, repr=False)

    def row(self):
        d = asdict(self)
        return {k: d[k] for k in COLUMNS}


def _decompression_energy(sim) -> float:
    """KE the density solve may give a start that is compressed (two overlapping blocks): it removes
    at most MAX_DECOMPRESSION rho0 per step, so a compressed particle leaves at up to
    MAX_DECOMPRESSION dx / max_dt; this counts 1/2 m of that speed squared for each particle that
    starts above rest density (0 for a lattice at rest)."""
    from ..engine.density import compute_density
    from ..engine.pressure_dfsph import MAX_DECOMPRESSION

    if sim.scene.solver.pressure != "dfsph":
        return 0.0
    sim.p.neighbours()
    compute_density(sim.p)
    compressed = int((sim.p.rho.to_numpy()[: sim.n] > 1.0 + 0.01).sum())
    v = MAX_DECOMPRESSION * sim.p.spacing / sim.scene.solver.max_dt
    return 0.5 * sim.particle_mass * compressed * v * v


def _fluid_surface_area(scene):
    """Sum of the fluid blocks' surface areas (an upper bound of the initial free surface)."""
    a = 0.0
    for b in scene.fluid:
        e = [b.max[i] - b.min[i] for i in range(3)]
        a += 2 * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
    return a


_SIMS: dict = {}  # reuse=True: the last Simulation built per shape (its compiled kernels)


def _simulation(scene, arch, reuse):
    """A Simulation of ``scene``: a new one, or (``reuse``) the last one of the same shape reset to
    ``scene`` in place (Simulation.reset: no field allocated, no kernel compiled, as a live preset
    switch) when the scene fits its capacity."""
    from ..engine.simulation import Simulation, state_shape

    if not reuse:
        return Simulation(scene, arch=arch)
    key = (arch, state_shape(scene))
    sim = _SIMS.get(key)
    if sim is not None and sim.compatible(scene):
        sim.reset(scene)
        return sim
    sim = _SIMS[key] = Simulation(scene, arch=arch)
    return sim


def run_case(source, steps=DEFAULT_STEPS, arch="cpu", name=None, reuse=False) -> CaseResult:
    """Load and run one stress case (a preset path or dict) for ``steps`` steps, with the checks above.

    ``reuse``: run on the last Simulation of the same shape, reset to this scene (saves the kernels'
    compile, seconds per case; the tests use it). ``wall_s`` then leaves the compile out."""
    import numpy as np

    from ..scene import PresetError, load_preset

    name = name or (Path(source).stem if not isinstance(source, dict) else "<dict>")
    res = CaseResult(case=name)
    try:
        scene = load_preset(source)
    except PresetError as e:
        res.status, res.reason = "refused", str(e)
        return res

    from ..engine.simulation import SimulationError

    t0 = time.perf_counter()
    res.requested_max_dt = scene.solver.max_dt
    try:
        sim = _simulation(scene, arch, reuse)
    except SimulationError as e:
        res.status, res.reason = "failed", f"setup: {e}"
        return res
    res.n = sim.n
    from ..engine.health import HealthMonitor

    monitor = HealthMonitor(scene, n_particles=sim.n)
    size = np.asarray(scene.container.size, float)
    g = float(np.linalg.norm(scene.solver.gravity))
    mass = sim.particle_mass * sim.n
    has_magnets = bool(scene.magnets)
    res.speed_bound = monitor.bounds.speed
    surface_energy = scene.material.surface_tension * _fluid_surface_area(scene)
    e_tol = surface_energy + ENERGY_DISCRETISATION * mass * max(g, 9.81) * size[2] + _decompression_energy(sim)
    pe0 = sim.potential_energy()

    dts, limits = [], {}
    vmax = ke_max = err_max = comp_max = 0.0
    bound_seen = 0.0
    settle = max(SETTLE_STEPS, steps // 10)
    problem = ""
    for k in range(steps):
        try:
            dt = sim.step()
        except SimulationError as e:
            problem = str(e)
            break
        dts.append(dt)
        lim = sim.stats.dt_limit
        limits[lim] = limits.get(lim, 0) + 1
        x, v, rho = sim.positions(), sim.velocities(), sim.densities() / sim.p.rho0
        if not (np.isfinite(x).all() and np.isfinite(v).all() and np.isfinite(rho).all()):
            problem = f"step {k}: NaN/Inf in the particle state"
            break
        if (x < -1e-6).any() or (x > size + 1e-6).any():
            out = int(((x < -1e-6) | (x > size + 1e-6)).any(axis=1).sum())
            problem = f"step {k}: {out} particles outside the container"
            break
        speed = float(np.sqrt((v.astype(np.float64) ** 2).sum(1)).max())
        vmax = max(vmax, speed)
        ke = sim.kinetic_energy()
        ke_max = max(ke_max, ke)
        if has_magnets:
            bound = monitor.bounds.kinetic_energy
        else:
            bound = min(max(pe0 - sim.potential_energy(), 0.0) + e_tol, monitor.bounds.kinetic_energy)
        bound_seen = max(bound_seen, bound)
        err_max = max(err_max, float(np.abs(rho - 1.0).mean()))
        # particles inside the fluid (>= 8 fluid neighbours): spray and lone particles on a wall are
        # left free by the pressure solver by design (DFSPH's spray rule), so not counted
        nb, cnt = sim.p.grid.nb.to_numpy()[: sim.n], sim.p.grid.nb_count.to_numpy()[: sim.n]
        full = ((nb < sim.n) & (np.arange(nb.shape[1]) < cnt[:, None])).sum(1) >= 8
        if k >= settle and full.any():
            comp_max = max(comp_max, float(np.maximum(rho[full] - 1.0, 0.0).mean()))
        # a broken bound is recorded (the first one) but the run goes on, so the table shows how far it went
        new = monitor.check(sim)
        if new and not problem:
            problem = f"step {k}: {new[0]}"
        if ke > bound and not problem:
            what = "the health bound" if has_magnets else "PE released + surface energy + 2 %"
            problem = f"step {k}: kinetic energy {ke:.3g} J above {what} = {bound:.3g} J"
    res.wall_s = time.perf_counter() - t0
    res.steps = len(dts)
    res.sim_time = float(sim.time)
    res.dt_trace = dts
    if dts:
        res.dt_min, res.dt_mean, res.dt_max = float(min(dts)), float(np.mean(dts)), float(max(dts))
    res.dt_limits = " ".join(f"{k}:{v}" for k, v in sorted(limits.items(), key=lambda kv: -kv[1]))
    res.max_speed, res.max_ke, res.energy_bound = vmax, ke_max, bound_seen
    res.max_density_error, res.max_compression = err_max, comp_max
    if not problem and comp_max > COMPRESSION_BOUND:
        problem = f"mean compression {comp_max:.3g} above {COMPRESSION_BOUND}"
    if problem:
        res.status, res.reason = "failed", problem
    return res


def _case_job(job) -> CaseResult:
    """One case as a job of run.cluster.map_jobs (a module function: Ray pickles it by name)."""
    path, steps, arch = job
    return run_case(path, steps=steps, arch=arch)


def run_all(preset_dir=DEFAULT_DIR, steps=DEFAULT_STEPS, arch="cpu", progress=None, workers=None, address=None):
    """Every case of the folder, in name order. ``workers``: run them as that many Ray jobs at once
    (each in a fresh process; ``address`` joins a cluster), through run.cluster.map_jobs like the
    sweeps; None: one after another in this process."""
    paths = sorted(Path(preset_dir).glob("*.toml"))
    jobs = [(str(p), steps, arch) for p in paths]
    out = [None] * len(jobs)
    if workers:
        from ..run.cluster import map_jobs

        results = map_jobs(_case_job, jobs, workers=workers, address=address)
    else:
        results = ((i, _case_job(job)) for i, job in enumerate(jobs))  # exceptions propagate, as before
    for i, r in results:
        if isinstance(r, Exception):
            raise r
        out[i] = r
        if progress:
            progress(r)
    return out


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def format_table(results, markdown=False):
    cols = ["case", "n", "steps", "sim_time", "dt_min", "dt_mean", "dt_max", "max_speed", "speed_bound", "max_ke", "energy_bound",
            "max_density_error", "max_compression", "wall_s", "status", "reason"]
    rows = [[_fmt(getattr(r, c)) for c in cols] for r in results]
    if markdown:
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(x.replace("|", "/") for x in row) + " |" for row in rows]
        return "\n".join(lines)
    w = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols[:-1])]
    fmt = lambda row: "  ".join(x.ljust(w[i]) for i, x in enumerate(row[:-1])) + "  " + row[-1]  # noqa: E731
    return "\n".join([fmt(cols)] + [fmt(r) for r in rows])


def write_outputs(results, out_dir, command, machine):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "stability.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=COLUMNS)
        wr.writeheader()
        for r in results:
            wr.writerow({k: _fmt(v) for k, v in r.row().items()})
    md = [
        "# Stability report: stiff and extreme cases",
        "",
        f"Regenerate: `{command}`",
        "",
        f"Machine: {machine}. Presets: `presets/stress/*.toml` (each file's first line says what it stresses).",
        "",
        "Status: **ok** = all checks held for every step; **refused** = the preset loader rejected a value "
        "outside the schema (reason = its message, naming the key); **failed** = a check broke or the "
        "engine stopped with a SimulationError (reason says which). Exit code is non-zero if any case failed.",
        "",
        "Checks after every step (bounds in `ferro_art/report/stability.py` and `ferro_art/engine/health.py`): "
        "finite state; every particle in the container; the health monitor of every run (what `simulate --strict` "
        "stops on): max speed <= max(4 v_ref, 0.5 m/s), v_ref = sqrt(2 (g H + a_cap L + sigma dA / M)) "
        "(H the container height along gravity, a_cap = kelvin_force_max g with magnets, L the longest side, "
        "sigma dA the surface energy the free surface can release), KE <= 2 (M g H + M a_cap L + sigma dA) + "
        "M (0.5 m/s)^2 / 2, no 10 unconverged magnetization solves in a row; without magnets also "
        "KE <= PE released + sigma A0 + 0.02 M g Lz (no energy from nowhere); mean compression "
        f"mean(max(rho/rho0 - 1, 0)) over particles with >= 8 fluid neighbours <= {COMPRESSION_BOUND} after the first 10 % of steps (at least {SETTLE_STEPS}). "
        "`max_density_error` is the max over steps of mean |rho/rho0 - 1| (it includes the free-surface "
        "deficit, large for tiny scenes). `energy_bound` is the largest bound value seen. Times in s, "
        "energies in J, speeds in m/s.",
        "",
        format_table(results, markdown=True),
        "",
        "Time-step limits that set dt (counts of steps):",
        "",
    ]
    md += [f"- {r.case}: {r.dt_limits or '-'}" for r in results]
    notes = [f"- **{r.case}**: {FINDINGS[r.case]}" for r in results if r.case in FINDINGS]
    if notes:
        md += ["", "Findings (measured while writing this report):", ""] + notes
    (out / "stability.md").write_text("\n".join(md) + "\n")


def add_arguments(parser):
    parser.add_argument("preset_dir", nargs="?", default=DEFAULT_DIR, help="folder of stress presets (*.toml)")
    parser.add_argument("--out", default="docs/stability", help="where stability.csv and stability.md go")
    parser.add_argument("--steps", type=int, default=None, help=f"steps per case (default {DEFAULT_STEPS})")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} steps per case")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help='run the cases as N Ray jobs at once (pip install "ferro-art[cluster]")')
    parser.add_argument("--ray-address", default=None, help="join this Ray cluster (default: a local Ray)")


def run(args) -> int:
    import platform
    import sys

    from ..engine import backend

    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    if not Path(args.preset_dir).is_dir():
        print(f"stability: preset folder not found: {args.preset_dir}", file=sys.stderr)
        return 2
    workers = getattr(args, "workers", None)
    if workers is not None:
        from ..run.cluster import ClusterError, require_ray

        if workers < 1:
            print(f"stability: --workers must be at least 1, got {workers}", file=sys.stderr)
            return 2
        try:
            require_ray()
        except ClusterError as e:
            print(f"stability: {e}", file=sys.stderr)
            return 2
    arch = backend.init(getattr(args, "arch", "auto"))
    print(f"stability: {args.preset_dir}, {steps} steps per case, arch {arch}", flush=True)
    results = run_all(args.preset_dir, steps, arch, progress=lambda r: print(
        f"  {r.case}: {r.status} ({r.steps} steps, {r.wall_s:.1f} s) {r.reason}", flush=True),
        workers=workers, address=getattr(args, "ray_address", None))
    print(format_table(results))
    parts = ["ferro-art report stability", args.preset_dir, "--out", args.out]
    if args.steps:
        parts += ["--steps", str(args.steps)]
    elif args.quick:
        parts.append("--quick")
    if getattr(args, "arch", "auto") != "auto":
        parts += ["--arch", args.arch]
    machine = f"{platform.machine()} {platform.system()}, {arch}, {__import__('os').cpu_count()} CPU cores"
    write_outputs(results, args.out, " ".join(parts), machine)
    failed = [r.case for r in results if r.status == "failed"]
    print(f"wrote {args.out}/stability.csv and stability.md; {len(failed)} failed" + (f": {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
