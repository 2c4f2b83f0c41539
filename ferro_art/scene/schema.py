"""The preset schema: every key a preset may hold, its type, default, allowed range and unit.

A preset is TOML; this module is the single source of truth for what it may contain.
``docs/presets.md`` is generated from it (``python -m ferro_art.scene.docs``), and the
loader (``load.py``) validates against it. All values are SI (m, s, kg, A, A/m, N/m).

Each section is a dict ``key -> Key`` (a leaf) or ``key -> Section`` / ``List`` (nesting).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

SUPPORTED_VERSIONS = (1,)


@dataclass(frozen=True)
class Key:
    """One leaf value.

    kind: "float", "int", "bool", "str", "vec3", "file", "floats" (list of floats)
    lo/hi: inclusive range for numbers (for vec3: per component); choices: allowed strings.
    default: value used when the key is absent; ``REQUIRED`` when it must be given.
    """

    kind: str
    default: Any
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    unit: str = ""
    lo_open: bool = False  # lo is exclusive (value must be > lo)


REQUIRED = object()


@dataclass(frozen=True)
class Section:
    keys: dict
    doc: str
    optional: bool = False  # True: absent section -> None (the stage it drives is left out)


@dataclass(frozen=True)
class List:
    item: Section
    doc: str
    max_len: int = 64


def _vec(default, doc, lo=None, hi=None, unit="m"):
    return Key("vec3", default, doc, lo=lo, hi=hi, unit=unit)


KEYFRAME = Section(
    {
        "t": Key("float", REQUIRED, "time of this keyframe", lo=0.0, hi=1e6, unit="s"),
        "position": _vec(None, "magnet position at time t (absent: unchanged)", -10, 10),
        "direction": _vec(None, "magnet axis at time t (absent: unchanged)", -1e3, 1e3, unit=""),
        "strength": Key("float", None, "magnet strength at time t (absent: unchanged)", lo=-1e9, hi=1e9),
        "on": Key("bool", None, "magnet switched on at time t (absent: unchanged)"),
    },
    "A keyframe of a magnet's animation; values are interpolated linearly between keyframes "
    "(``on`` steps).",
)

MAGNET = Section(
    {
        "type": Key(
            "str",
            "bar",
            "bar: the paper's two-charge bar magnet (eq. 4-5); dipole: point dipole; "
            "coil: circular current loop (electromagnet, strength is the current)",
            choices=("bar", "dipole", "coil"),
        ),
        "position": _vec(REQUIRED, "centre of the magnet", -10, 10),
        "direction": _vec((0.0, 0.0, 1.0), "axis, south to north pole (normalised on load)", -1e3, 1e3, unit=""),
        "strength": Key(
            "float",
            REQUIRED,
            "bar: pole strength q_m in A m; dipole: moment |m| in A m^2; coil: current I in A "
            "(times turns)",
            lo=-1e9,
            hi=1e9,
        ),
        "length": Key("float", 0.02, "bar: distance between the poles", lo=1e-5, hi=10.0, unit="m"),
        "radius": Key("float", 0.01, "coil: loop radius", lo=1e-5, hi=10.0, unit="m"),
        "turns": Key("int", 1, "coil: number of turns", lo=1, hi=1_000_000),
        "on": Key("bool", True, "magnet active at t = 0"),
        "keyframes": List(KEYFRAME, "animation over time, sorted by t", max_len=10_000),
        # live control ranges (OSC's normalised addresses, OSCQuery, the control page)
        "strength_min": Key("float", None, "live: strength at control 0 (absent: 0, or 2x strength if that is negative)",
                            lo=-1e9, hi=1e9),
        "strength_max": Key("float", None, "live: strength at control 1 (absent: 2x strength, or 0)", lo=-1e9, hi=1e9),
        "response": Key("float", 1.0, "live: strength = min + u^response (max - min) for a control u in 0..1 "
                        "(1 linear; 2 finer near min)", lo=0.1, hi=10.0, unit=""),
        "position_min": _vec(None, "live: lower corner of the box positions map onto (absent: the container, "
                             "extended below its floor by its height)", -10, 10),
        "position_max": _vec(None, "live: upper corner of that box (absent: the container's top corner)", -10, 10),
    },
    "A magnet. Any number may be given; an empty list (or none) runs no magnetics at all.",
)

FLUID_BLOCK = Section(
    {
        "min": _vec(REQUIRED, "lower corner of the block", -10, 10),
        "max": _vec(REQUIRED, "upper corner of the block", -10, 10),
    },
    "A box filled with fluid particles on a cubic lattice of ``particles.spacing``.",
)

SCHEMA = Section(
    {
        "version": Key("int", REQUIRED, "preset format version", lo=1, hi=1),
        "name": Key("str", "", "human-readable name"),
        "seed": Key("int", 0, "seed for the initial jitter; same preset + seed + arch on one machine -> same run", lo=0, hi=2**31 - 1),
        "container": Section(
            {
                "size": _vec(REQUIRED, "inner size of the box container; its floor's corner is the origin", 1e-4, 100),
            },
            "The solid container: a closed box (floor, walls, lid) that no particle can leave.",
        ),
        "fluid": List(FLUID_BLOCK, "fluid blocks (at least one)", max_len=64),
        "particles": Section(
            {
                "spacing": Key("float", REQUIRED, "initial particle spacing", lo=1e-5, hi=1.0, unit="m"),
                "jitter": Key("float", 0.0, "random initial displacement, in units of spacing", lo=0.0, hi=0.5),
                "max_count": Key("int", 200_000, "refuse scenes with more fluid particles than this", lo=1, hi=10_000_000),
                "capacity": Key("int", 0, "fluid particles the engine's fields are sized for (0 or less than the scene's count: that count); live: a reload or a show preset with up to this many particles (same container and spacing) reuses the compiled kernels instead of building", lo=0, hi=10_000_000),
                "max_neighbours": Key("int", 80, "slots of each particle's neighbour list; fluid at rest has ~33 neighbours (h = 2 spacings), so 80 holds fluid compressed ~2.4x. A particle with more keeps a truncated list: counted in the step's stats, a health warning that names the value to set here (simulate --strict stops). Memory: 16 bytes per slot and particle; a new value builds the engine anew (live: a compile)", lo=40, hi=512),
            },
            "Particle discretisation.",
        ),
        "material": Section(
            {
                "rest_density": Key("float", 1200.0, "rest density of the ferrofluid", lo=1.0, hi=1e5, unit="kg/m^3"),
                "outer_density": Key("float", 1.2, "density of the medium above the fluid (air)", lo=0.0, hi=1e5, unit="kg/m^3"),
                "viscosity": Key("float", 5e-6, "kinematic viscosity", lo=0.0, hi=10.0, unit="m^2/s"),
                "surface_tension": Key("float", 0.025, "surface tension coefficient sigma", lo=0.0, hi=100.0, unit="N/m"),
                "surface_tension_model": Key(
                    "str",
                    "akinci2013",
                    "akinci2013: cohesion + curvature (Akinci et al. 2013); paper: eq. 3, "
                    "k sum x_ij/|x_ij|^2 clamped at 0.5 spacing; none: off",
                    choices=("akinci2013", "paper", "none"),
                ),
                "susceptibility": Key("float", 1.0, "magnetic susceptibility chi (linear fluid)", lo=0.0, hi=100.0),
            },
            "Fluid parameters, SI.",
        ),
        "solver": Section(
            {
                "pressure": Key("str", "dfsph", "dfsph (divergence-free SPH, default) or wcsph (reference)", choices=("dfsph", "wcsph")),
                "gravity": _vec((0.0, 0.0, -9.81), "gravitational acceleration", -1e4, 1e4, unit="m/s^2"),
                "max_dt": Key("float", 2e-3, "largest time step", lo=1e-7, hi=1.0, unit="s", lo_open=True),
                "min_dt": Key("float", 1e-6, "smallest time step; needing less is reported as a failure", lo=1e-9, hi=1.0, unit="s"),
                "cfl": Key("float", 0.4, "CFL number: dt <= cfl * h / v_max", lo=0.01, hi=1.0),
                "max_density_error": Key("float", 0.0005, "dfsph: mean density error tolerance (fraction)", lo=1e-5, hi=0.2),
                "max_divergence_error": Key("float", 0.01, "dfsph: divergence error tolerance (fraction per second * dt)", lo=1e-5, hi=1.0),
                "min_iterations": Key("int", 2, "dfsph: least pressure iterations", lo=1, hi=1000),
                "max_iterations": Key("int", 100, "dfsph: most pressure iterations per step", lo=1, hi=10_000),
                "stiffness": Key("float", 50.0, "wcsph: speed of sound = stiffness * sqrt(g * fluid height)", lo=1.0, hi=1e5),
            },
            "Time integration and pressure.",
        ),
        "magnets": List(MAGNET, "magnets; none -> no magnetics stage", max_len=64),
        "magnetization": Section(
            {
                "method": Key(
                    "str",
                    "krylov",
                    "krylov: matrix-free GMRES on (I - chi V T) H = H_ext (default); fixed_point: the paper's "
                    "iteration; neighbours: the paper's neighbours-only sum ('error 2'); external: external field only",
                    choices=("krylov", "fixed_point", "neighbours", "external"),
                ),
                "tol": Key("float", 1e-4, "relative residual tolerance", lo=1e-9, hi=1.0),
                "max_iter": Key("int", 50, "most iterations per solve", lo=1, hi=10_000),
                "every": Key("int", 1, "re-solve every k-th step (warm start between)", lo=1, hi=1000),
                "kelvin_force_max": Key("float", 200.0, "cap on Kelvin acceleration near the magnet, in g", lo=0.0, hi=1e6),
                "normal_traction": Key(
                    "bool", False,
                    "add the free surface's magnetic normal traction mu0 Mn^2/2: the mound over a magnet then "
                    "follows the full ferrohydrodynamic Bernoulli balance (without it only its Mbar H part); above Mc "
                    "the SPH surface itself then grows Rosensweig waves (docs/physics.md 6.5)"),
                "pressure_gauge": Key(
                    "bool", True,
                    "let the pressure carry the Kelvin potential above its free-surface level: the same flow, but "
                    "the time step follows the forces near the surface, not the 10-40 g that pressure balances at the floor "
                    "over a magnet (docs/physics.md 6.6)"),
            },
            "Magnetization solve and Kelvin force (used only when there are magnets).",
        ),
        "spikes": Section(
            {
                "enabled": Key("bool", True, "map Rosensweig spikes on the surface (needs magnets)"),
                "beta": Key("float", 0.3, "spike height (tip to trough) at onset, in onset wavelengths; grows with M/Mc (eq. 15 C0 = beta H), at most one wavelength", lo=0.0, hi=100.0),
                "pattern": Key("str", "auto", "hexagonal, square, or auto (squares at high field)", choices=("auto", "hexagonal", "square")),
                "square_above": Key("float", 3.0, "auto: switch to squares above this many times Mc", lo=1.0, hi=1e3),
                "wavelength_exponent": Key("float", 0.25, "spacing law lambda = lambda_c (Mc/M)^p above onset", lo=0.0, hi=2.0),
                "time_constant": Key("float", 0.15, "growth/decay time constant of the spikes", lo=0.0, hi=100.0, unit="s"),
                "hysteresis": Key("float", 0.1, "spikes vanish only below (1 - hysteresis) Mc", lo=0.0, hi=0.9),
            },
            "Procedural spike height field (used only when there are magnets).",
        ),
        "render": Section(
            {
                "width": Key("int", 640, "frame width", lo=16, hi=7680),
                "height": Key("int", 360, "frame height", lo=16, hi=4320),
                "fps": Key("float", 30.0, "output frame rate", lo=1.0, hi=240.0, unit="1/s"),
                "grid": Key("int", 96, "surface grid cells along the longest container side", lo=8, hi=1024),
                "camera_position": _vec(None, "camera position (absent: a 3/4 view of the container)", -100, 100),
                "camera_target": _vec(None, "point the camera looks at (absent: the fluid's centre)", -100, 100),
                "fov": Key("float", 40.0, "vertical field of view", lo=1.0, hi=170.0, unit="deg"),
                "light_direction": _vec((-0.4, -0.6, 1.0), "direction towards the key light", -1e3, 1e3, unit=""),
                "march_step": Key("float", 0.5, "ray-march step in surface grid cells", lo=0.05, hi=4.0),
                "exposure": Key("float", 1.0, "image exposure", lo=0.01, hi=100.0),
                "aa": Key("bool", True, "anti-alias silhouettes and spike outlines (adaptive supersampling; off is cheaper live on a CPU)"),
                "live_scale": Key("float", 1.0, "live: internal render size as a fraction of width x height, upscaled to it", lo=0.05, hi=1.0),
            },
            "Off-screen renderer.",
            optional=True,
        ),
        "live": Section(
            {
                "clock": Key(
                    "str",
                    "wall",
                    "live: the time that drives the spikes' growth and decay and the envelope of [inputs.audio]'s "
                    "track. wall: wall time since the preset started playing or was reset (the track keeps the "
                    "beat; when the CPU can not keep up, the fluid moves in slow motion under spikes and a track "
                    "that do not); simulation: the simulation's time, so all of the picture slows down together "
                    "(the track too, and a pause holds the spikes). Keyframes always follow the simulation's time, "
                    "live input (OSC, --audio-in) is always now; render and simulate run on the simulation's time "
                    "anyway",
                    choices=("wall", "simulation"),
                ),
            },
            "The live loop (`ferro-art live`); the other commands ignore it.",
        ),
        "output": Section(
            {
                "path": Key("str", "", "default output file of `render` (relative to the working directory)"),
                "seconds": Key("float", 10.0, "default length of `render`", lo=0.0, hi=1e6, unit="s"),
            },
            "Defaults for offline output.",
            optional=True,
        ),
        "inputs": Section(
            {
                "osc": Section(
                    {
                        "host": Key("str", "127.0.0.1", "address the OSC server binds to"),
                        "port": Key("int", 9000, "UDP port", lo=0, hi=65535),
                        "status_host": Key("str", "", "send status messages to this host (empty: none)"),
                        "status_port": Key("int", 9001, "status UDP port", lo=1, hi=65535),
                    },
                    "OSC control; absent -> no server.",
                    optional=True,
                ),
                "audio": Section(
                    {
                        "file": Key("file", None, "audio track (WAV or anything ffmpeg decodes), relative to the preset; none: live --audio-in brings the sound (render and a live run without --audio-in need it)"),
                        "feature": Key("str", "envelope", "rms, envelope, low, mid, high or onset", choices=("rms", "envelope", "low", "mid", "high", "onset")),
                        "gain": Key("float", 1.0, "feature gain", lo=0.0, hi=1e4),
                        "threshold": Key("float", 0.0, "feature values below this read as 0", lo=0.0, hi=1.0),
                        "attack": Key("float", 0.01, "envelope attack time", lo=0.0, hi=10.0, unit="s"),
                        "release": Key("float", 0.2, "envelope release time", lo=0.0, hi=10.0, unit="s"),
                        "magnet": Key("int", 0, "index of the magnet driven", lo=0, hi=63),
                        "target": Key("str", "strength", "what the feature drives", choices=("strength", "height")),
                        "min": Key("float", 0.0, "value at feature 0 (strength, or z position for height)", lo=-1e9, hi=1e9),
                        "max": Key("float", 1.0, "value at feature 1", lo=-1e9, hi=1e9),
                    },
                    "Audio-reactive driver; absent -> no decoder.",
                    optional=True,
                ),
            },
            "Live inputs; every sub-section is optional and absent ones start nothing.",
            optional=True,
        ),
    },
    "A ferro-art scene.",
)
