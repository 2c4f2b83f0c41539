"""Run health: bounds a healthy run of a scene stays within, and a monitor that says when it does not.

The engine stops by itself on NaN/Inf and on a time-step collapse (SimulationError). A run can go
wrong long before that and still look finite: a pool flung against the lid at 10 m/s, a magnetization
solve that diverges at every step while the capped Kelvin force keeps the state finite. The
:class:`HealthMonitor` catches these from what the scene allows, not from tuned numbers:

- **speed**: nothing in the scene can give a particle more than the energy per unit mass of falling
  the container's height along gravity ``H``, of being pulled across the container's longest side
  ``L`` at the Kelvin cap ``a_cap = kelvin_force_max * 9.81`` (only with magnets and chi > 0), and of
  the surface energy the free surface can release (``sigma dA / M``, dA = initial free area minus the
  smallest free area the fluid's volume can have in the box: a corner eighth-sphere, an edge
  quarter-cylinder or a layer across the box). ``v_ref = sqrt(2 (g H + a_cap L + sigma dA / M))``,
  one particle falling freely over H reaches exactly ``sqrt(2 g H)``; a splash's jet tip can reach a
  few times the mean: bound ``max(SPEED_SAFETY * v_ref, SPEED_FLOOR)``.
- **kinetic_energy**: at most all of that energy, for all the mass:
  ``ENERGY_SAFETY * (M g H + M a_cap L + sigma dA) + M SPEED_FLOOR^2 / 2`` (factor 2: SPH does not
  conserve energy exactly; the floor term covers a scene where nothing supplies energy).
- **magnetization**: ``UNCONVERGED_SOLVES`` consecutive magnetization solves that did not reach
  their tolerance (a diverging fixed point, GMRES at max_iter): the Kelvin force then comes from a
  wrong field.
- **neighbours**: a step whose neighbour build dropped neighbours from full lists (more than
  ``particles.max_neighbours`` within h; engine/neighbours.py). Truncated lists give wrong densities
  and forces, silently; the warning names the count and the value of ``particles.max_neighbours``
  that would have held the largest list (or says that the fluid is compressed beyond any list).
  The lists are not grown during a run: a new width is a new field and every kernel compiled again
  (seconds, mid-show); a preset value is loaded once, and overflow means the fluid is compressed far
  past rest anyway, which the pressure solve should not allow.

Each kind is reported once, the first time it trips (time, value, bound). The checks read what the
engine already computed (``sim.stats``, one copy of the velocities per frame), so a frame costs
microseconds to milliseconds. ``observe_step`` reads only the step's stats (no copy) and may be called
after every step; ``check`` once per output frame.

Live: ``monitor = HealthMonitor(scene)``; after each frame ``for w in monitor.check(pipe.sim): log(w)``;
``monitor.stats()`` is the ``health`` key of the stats; ``monitor.reset(scene)`` on a reset or switch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .simulation import SimulationError

SPEED_SAFETY = 4.0  # on v_ref: a jet tip outruns the free-fall speed (dam-break fronts reach ~2 sqrt(g H))
ENERGY_SAFETY = 2.0  # on the energy all sources could supply at most (SPH energy is not exactly conserved)
SPEED_FLOOR = 0.5  # m/s: the least speed bound, for scenes where nothing supplies energy (zero gravity)
UNCONVERGED_SOLVES = 10  # consecutive unconverged magnetization solves (every 4 steps: 40 steps)
REST_NEIGHBOURS = 33.0  # neighbours within h = 2 spacings of fluid at rest: (4/3) pi 2^3 = 33.5, a lattice 32
NEIGHBOUR_HEADROOM = 1.25  # the suggested list width: the largest count found, plus this share, in 16s
G0 = 9.81  # kelvin_force_max is in units of this


def _num(x):
    """A JSON-safe number: None for NaN/Inf."""
    return x if math.isfinite(x) else None


class HealthError(SimulationError):
    """A health bound was broken and the run was asked to stop (``--strict``)."""


@dataclass(frozen=True)
class HealthWarning:
    kind: str  # speed, kinetic_energy, magnetization, neighbours
    time: float  # simulated seconds when it first tripped
    value: float
    bound: float
    unit: str
    detail: str = ""

    def __str__(self) -> str:
        what = {"speed": "max speed", "kinetic_energy": "kinetic energy",
                "magnetization": "unconverged magnetization solves in a row"}.get(self.kind, self.kind)
        if self.kind == "magnetization":
            msg = f"{int(self.value)} {what} (bound {int(self.bound)})"
        elif self.kind == "neighbours":
            msg = f"{int(self.value)} neighbours dropped from full lists (particles.max_neighbours = {int(self.bound)})"
        else:
            msg = f"{what} {self.value:.3g} {self.unit} above the bound {self.bound:.3g} {self.unit}"
        return f"health warning: t = {self.time:.4f} s: {msg}" + (f"; {self.detail}" if self.detail else "")

    def as_dict(self) -> dict:
        return {"kind": self.kind, "time": self.time, "value": _num(self.value), "bound": self.bound,
                "unit": self.unit, "detail": self.detail}


@dataclass(frozen=True)
class HealthBounds:
    speed: float  # m/s
    kinetic_energy: float  # J
    unconverged_solves: int
    max_neighbours: int = 80  # slots of a neighbour list (particles.max_neighbours)
    # what they are made of (for the messages and the tests)
    height: float = 0.0  # container extent along gravity, m
    length: float = 0.0  # longest container side, m (Kelvin)
    gravity: float = 0.0  # |g|, m/s^2
    a_cap: float = 0.0  # Kelvin acceleration cap, m/s^2 (0: no magnetics)
    mass: float = 0.0  # fluid mass, kg
    surface_release: float = 0.0  # sigma dA, J
    v_ref: float = 0.0  # sqrt(2 (g H + a_cap L + sigma dA / M)), m/s

    def speed_basis(self) -> str:
        """How the speed bound was made, for the warning."""
        parts = [f"free fall over {self.height:.3g} m"]
        if self.a_cap > 0:
            parts.append(f"Kelvin cap {self.a_cap:.4g} m/s^2 over {self.length:.3g} m")
        if self.surface_release > 0:
            parts.append(f"surface energy {self.surface_release:.3g} J")
        return f"bound = max({SPEED_SAFETY:g} v_ref, {SPEED_FLOOR:g} m/s), v_ref = {self.v_ref:.3g} m/s from " + ", ".join(parts)

    def as_dict(self) -> dict:
        return {"speed": self.speed, "kinetic_energy": self.kinetic_energy,
                "unconverged_solves": self.unconverged_solves, "max_neighbours": self.max_neighbours}


def _free_area(scene) -> float:
    """Area of the fluid blocks' faces that do not lie on a container wall (an upper bound of the
    initial free surface: overlapping blocks count twice)."""
    size = [float(c) for c in scene.container.size]
    tol = 0.5 * scene.particles.spacing
    area = 0.0
    for b in scene.fluid:
        lo = [max(0.0, float(b.min[a])) for a in range(3)]
        hi = [min(size[a], float(b.max[a])) for a in range(3)]
        e = [max(hi[a] - lo[a], 0.0) for a in range(3)]
        for a in range(3):
            face = e[(a + 1) % 3] * e[(a + 2) % 3]
            area += face * ((lo[a] > tol) + (hi[a] < size[a] - tol))
    return area


def min_free_area(volume: float, size) -> float:
    """The smallest free surface a fluid of ``volume`` can have in a box (walls at 90 degrees
    contact): the least of a corner eighth-sphere, an edge quarter-cylinder along each axis and a
    layer across the box, each where it fits."""
    size = sorted(float(c) for c in size)
    if volume <= 0:
        return 0.0
    cands = []
    r = (6.0 * volume / math.pi) ** (1.0 / 3.0)  # (1/8)(4/3) pi r^3 = V
    if r <= size[0]:
        cands.append(0.5 * math.pi * r * r)
    for a in range(3):
        L = size[a]
        others = [size[b] for b in range(3) if b != a]
        r = math.sqrt(4.0 * volume / (math.pi * L))  # (pi/4) r^2 L = V
        if r <= min(others):
            cands.append(0.5 * math.pi * r * L)
        cands.append(others[0] * others[1])  # a layer normal to axis a
    return min(cands)


def health_bounds(scene, n_particles: int | None = None) -> HealthBounds:
    """The bounds of a healthy run of ``scene`` (module docstring)."""
    import numpy as np

    from ..scene import count_fluid_particles

    size = np.asarray(scene.container.size, float)
    gvec = np.asarray(scene.solver.gravity, float)
    g = float(np.linalg.norm(gvec))
    height = float(np.abs(gvec) @ size / g) if g > 0 else 0.0  # extent of the box along gravity
    length = float(size.max())
    dx = float(scene.particles.spacing)
    n = count_fluid_particles(scene) if n_particles is None else int(n_particles)
    volume = n * dx**3
    mass = float(scene.material.rest_density) * volume
    a_cap = 0.0
    if scene.magnets and scene.material.susceptibility > 0:
        a_cap = float(scene.magnetization.kelvin_force_max) * G0
    m = scene.material
    sigma = float(m.surface_tension) if m.surface_tension_model != "none" else 0.0
    surface = sigma * max(_free_area(scene) - min_free_area(volume, size), 0.0)
    per_mass = g * height + a_cap * length + (surface / mass if mass > 0 else 0.0)
    v_ref = math.sqrt(2.0 * per_mass)
    return HealthBounds(
        speed=max(SPEED_SAFETY * v_ref, SPEED_FLOOR),
        kinetic_energy=ENERGY_SAFETY * (mass * (g * height + a_cap * length) + surface) + 0.5 * mass * SPEED_FLOOR**2,
        unconverged_solves=UNCONVERGED_SOLVES, max_neighbours=int(scene.particles.max_neighbours),
        height=height, length=length, gravity=g, a_cap=a_cap, mass=mass, surface_release=surface, v_ref=v_ref,
    )


def neighbour_advice(most: int) -> str:
    """What to change when a list of ``particles.max_neighbours`` slots was too short for ``most``."""
    from ..scene.schema import SCHEMA

    hi = int(SCHEMA.keys["particles"].keys["max_neighbours"].hi)
    want = 16 * math.ceil(NEIGHBOUR_HEADROOM * most / 16)
    squeeze = f"the fluid there is compressed ~{most / REST_NEIGHBOURS:.1f}x (rest: ~{REST_NEIGHBOURS:.0f} neighbours)"
    if want <= hi:
        return f"set particles.max_neighbours = {want} in the preset; {squeeze}"
    return (f"{squeeze}, more than particles.max_neighbours (at most {hi}) can hold: find what presses it "
            "(overlapping fluid blocks, a magnet, solver.max_density_error)")


@dataclass
class _Peaks:
    speed: float = 0.0
    kinetic_energy: float = 0.0
    unconverged_run: int = 0
    neighbour_overflow_steps: int = 0  # steps whose lists dropped neighbours
    neighbour_max: int = 0  # the largest neighbour count a list needed


class HealthMonitor:
    """Checks a running Simulation against :func:`health_bounds` of its scene.

    ``observe_step(sim)`` after a step (reads ``sim.stats`` only), ``check(sim)`` once per output
    frame (also copies the velocities: max speed and kinetic energy now). Both return the warnings
    that are new (each kind once); ``warnings`` keeps them all, ``on_warning(w)`` is called for each.
    """

    KINDS = ("speed", "kinetic_energy", "magnetization", "neighbours")

    def __init__(self, scene, n_particles: int | None = None, on_warning=None):
        self.on_warning = on_warning
        self.reset(scene, n_particles)

    def reset(self, scene=None, n_particles: int | None = None) -> None:
        """Start over (a reset or a switch to ``scene``): bounds, counters and warnings."""
        if scene is not None:
            self.scene = scene
            self.bounds = health_bounds(scene, n_particles)
        self.warnings: list[HealthWarning] = []
        self.peaks = _Peaks()
        self._checked = False  # check() ran (the kinetic energy was measured)
        self._restart_counters()

    def _restart_counters(self):
        self._last_time = -1.0
        self._unconv = 0  # magnetics.unconverged seen last
        self._solves = 0  # solves seen last
        self._run = 0  # unconverged solves in a row (a lower bound when observed once per frame)
        self._nb_steps = 0  # sim.neighbour_overflow_steps seen last

    @property
    def ok(self) -> bool:
        return not self.warnings

    def _trip(self, kind, time, value, bound, unit, detail="") -> list:
        if any(w.kind == kind for w in self.warnings):
            return []
        w = HealthWarning(kind, float(time), float(value), float(bound), unit, detail)
        self.warnings.append(w)
        if self.on_warning is not None:
            self.on_warning(w)
        return [w]

    def _speed(self, sim, speed) -> list:
        b = self.bounds
        if not math.isfinite(speed) or speed > self.peaks.speed:
            self.peaks.speed = speed if math.isfinite(speed) else math.inf
        if not (speed <= b.speed):  # NaN trips too
            return self._trip("speed", sim.time, speed, b.speed, "m/s", b.speed_basis())
        return []

    def _magnetization(self, sim) -> list:
        mag = getattr(sim, "magnetics", None)
        if mag is None:
            return []
        unconv = int(getattr(mag, "unconverged", 0))
        solves = getattr(mag, "solves", None)  # the stage's count of solves, or from its calls and `every`
        if solves is None and getattr(mag, "calls", None) is not None:
            every = max(1, int(getattr(getattr(mag, "cfg", None), "every", 1) or 1))
            solves = -(-int(mag.calls) // every)
        if unconv < self._unconv or (solves is not None and solves < self._solves):
            self._unconv, self._solves, self._run = 0, 0, 0  # the magnetics was reset
        d_unconv = unconv - self._unconv
        d_solves = (solves - self._solves) if solves is not None else d_unconv
        self._unconv = unconv
        if solves is not None:
            self._solves = solves
        if d_solves <= 0 and d_unconv <= 0:
            return []  # no solve since the last look
        if bool(getattr(sim.stats, "magnetization_converged", True)) and d_unconv < max(d_solves, 1):
            self._run = 0
        elif d_unconv >= d_solves:
            self._run += d_unconv  # every solve since the last look failed
        else:
            self._run = 1  # the last one failed; how many before it is not known
        self.peaks.unconverged_run = max(self.peaks.unconverged_run, self._run)
        if self._run >= self.bounds.unconverged_solves:
            info = getattr(mag, "last_info", {}) or {}
            detail = f"{sim.scene.magnetization.method}: {info.get('reason', '')}".strip(": ")
            return self._trip("magnetization", sim.time, self._run, self.bounds.unconverged_solves, "solves", detail)
        return []

    def _neighbours(self, sim) -> list:
        """The neighbour lists' overflow: of the last step (``sim.stats``) and, for a monitor that looks
        once a frame, of the steps between (the Simulation's counters since its reset)."""
        st = sim.stats
        dropped = int(getattr(st, "neighbour_overflow", 0))
        if hasattr(sim, "neighbour_overflow_steps"):
            # the counter, not the stats, says whether there is anything new: offline looks after each
            # step and again at the frame's end (check), at the same step
            steps = int(sim.neighbour_overflow_steps)
            if steps < self._nb_steps:
                self._nb_steps = 0  # the simulation was reset
            new_steps = steps - self._nb_steps
            self._nb_steps = steps
        else:
            new_steps = int(dropped > 0)  # a stand-in with the step's stats only: each look is a step
        if new_steps <= 0:
            return []
        most = max(int(getattr(st, "neighbour_max", 0)), int(getattr(sim, "neighbour_max_worst", 0)))
        p = self.peaks
        p.neighbour_overflow_steps += new_steps
        p.neighbour_max = max(p.neighbour_max, most)
        if dropped > 0:
            where = f"{int(getattr(st, 'neighbour_overflow_particles', 0))} particles with more than {self.bounds.max_neighbours}"
        else:  # a step between two looks: its counts are gone, the worst is kept
            dropped = int(getattr(sim, "neighbour_overflow_worst", 0))
            where = f"in {new_steps} step(s) since the last check, the worst shown"
        return self._trip("neighbours", sim.time, dropped, self.bounds.max_neighbours, "neighbours",
                          f"{where}, the most {most}; " + neighbour_advice(most))

    def observe_step(self, sim) -> list:
        """After one step: the step's max speed (``sim.stats.max_speed``) and the magnetization
        solve. No copy of any field."""
        if sim.time < self._last_time:  # the simulation was reset under us
            self._restart_counters()
        self._last_time = sim.time
        new = self._speed(sim, float(sim.stats.max_speed))
        return new + self._magnetization(sim) + self._neighbours(sim)

    def check(self, sim) -> list:
        """Once per output frame: :meth:`observe_step` plus the speed and kinetic energy now."""
        import numpy as np

        new = self.observe_step(sim)
        v = sim.velocities().astype(np.float64)
        v2 = (v * v).sum(1) if len(v) else np.zeros(1)
        new += self._speed(sim, float(np.sqrt(v2.max())))
        ke = 0.5 * sim.particle_mass * float(v2.sum())
        self._checked = True
        if not math.isfinite(ke) or ke > self.peaks.kinetic_energy:
            self.peaks.kinetic_energy = ke if math.isfinite(ke) else math.inf
        b = self.bounds
        if not (ke <= b.kinetic_energy):
            new += self._trip("kinetic_energy", sim.time, ke, b.kinetic_energy, "J",
                              "the most that gravity, the capped Kelvin force and the surface could supply")
        return new

    def summary(self) -> str:
        """One line: ok or the warnings' kinds, with the peaks seen against the bounds."""
        b, p = self.bounds, self.peaks
        peaks = f"max speed {p.speed:.3g} of {b.speed:.3g} m/s"
        if self._checked:
            peaks += f", max KE {p.kinetic_energy:.3g} of {b.kinetic_energy:.3g} J"
        if self.scene.magnets:
            peaks += f", unconverged in a row {p.unconverged_run} of {b.unconverged_solves}"
        if p.neighbour_overflow_steps:
            peaks += f", neighbour lists overflowed in {p.neighbour_overflow_steps} step(s), the most {p.neighbour_max} of {b.max_neighbours}"
        if self.ok:
            return f"health: ok ({peaks})"
        return f"health: {len(self.warnings)} warning(s): {', '.join(w.kind for w in self.warnings)} ({peaks})"

    def stats(self) -> dict:
        """For a stats JSON (live: the ``health`` key)."""
        return {"ok": self.ok, "warnings": [w.as_dict() for w in self.warnings],
                "bounds": self.bounds.as_dict(),
                "peaks": {"speed": _num(self.peaks.speed), "kinetic_energy": _num(self.peaks.kinetic_energy),
                          "unconverged_run": self.peaks.unconverged_run,
                          "neighbour_overflow_steps": self.peaks.neighbour_overflow_steps,
                          "neighbour_max": self.peaks.neighbour_max}}
