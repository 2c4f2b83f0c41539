"""The paper's Table 1, converted to SI once, here (presets/paper_table1.toml is generated from it).

Table 1 is in unstated simulation units. Our reading, and where we depart:
- length unit = 1 mm: particle radius 0.5 -> spacing 1 mm; support radius 1.3 -> 1.3 mm (we use
  2 spacings, see engine/kernels.py); 40,960 particles = a 64 x 64 x 10 mm pool in a 64 mm cube.
- dt 0.00075 -> max_dt = 0.00075 s (our step is adaptive below it).
- g 9.8 -> 9.8 m/s^2 (so the length unit can not really be mm: the paper mixes units;
  docs/physics.md §11).
- particle mass 0.016: with 1 mm spacing it would be 16 g/cm^3, so mass is not taken; rest
  density 1200 kg/m^3 (water-based ferrofluid) instead.
- viscosity 0.12 -> 0.12 mm^2/s = 1.2e-7 m^2/s kinematic.
- surface tension k 7.5 (eq. 3) -> the paper model with sigma = 0.025 N/m (our SI mapping of eq. 3).
- chi 0.01 -> 0.01 (kept: this is the paper's set-up; real fluids have 1..12).
- q_m 5.0 -> bar magnet q_m; with chi = 0.01 the onset field Hc is ~740 kA/m, so q_m is scaled to
  the pole strength giving H ~ Hc at the pool's floor (the paper shows spikes at t >= 5.2 s).
- mu = 4 pi 1e-7 -> mu0 (SI).
"""
from .animation import MagnetState  # noqa: F401  (documentation cross-reference)

TABLE1 = {
    "dt": 0.00075,
    "viscosity": 0.12,
    "particle_mass": 0.016,
    "particle_radius": 0.5,
    "support_radius": 1.3,
    "g": 9.8,
    "surface_tension_k": 7.5,
    "q_m": 5.0,
    "mu": 4e-7 * 3.141592653589793,
    "chi": 0.01,
}

LENGTH_UNIT = 1e-3  # m per simulation length unit
PARTICLES = (64, 64, 10)


def paper_preset() -> dict:
    """The paper's set-up as a preset dict (SI)."""
    dx = 2 * TABLE1["particle_radius"] * LENGTH_UNIT
    nx, ny, nz = PARTICLES
    side = nx * dx
    return {
        "version": 1,
        "name": "paper-table1",
        "container": {"size": [side, side, side]},
        "fluid": [{"min": [0.0, 0.0, 0.0], "max": [nx * dx, ny * dx, nz * dx]}],
        "particles": {"spacing": dx},
        "material": {
            "rest_density": 1200.0,
            "viscosity": TABLE1["viscosity"] * LENGTH_UNIT**2,
            "surface_tension": 0.025,
            "surface_tension_model": "paper",
            "susceptibility": TABLE1["chi"],
        },
        "solver": {"max_dt": TABLE1["dt"], "gravity": [0.0, 0.0, -TABLE1["g"]]},
        "magnets": [
            {
                "type": "bar",
                "position": [side / 2, side / 2, -0.04],
                "direction": [0.0, 0.0, 1.0],
                "strength": 600.0,
                "length": 0.02,
                "keyframes": [
                    {"t": 0.0, "position": [side / 2, side / 2, -0.04]},
                    {"t": 10.0, "position": [side / 2, side / 2, -0.0105]},
                ],
            }
        ],
        "magnetization": {"method": "fixed_point"},
        "render": {"width": 640, "height": 360},
        "output": {"path": "out/paper_table1.mp4", "seconds": 10.0},
    }


def to_toml(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer for preset dicts (tables, arrays of tables, inline keyframes)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            if v and isinstance(v[0], dict):
                return "[\n" + ",\n".join("  { " + ", ".join(f"{k} = {val(x)}" for k, x in it.items()) + " }" for it in v) + ",\n]"
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and isinstance(v[0], dict) and k != "keyframes":
            tables.append((k, v, True))
        else:
            lines.append(f"{k} = {val(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v, is_list in tables:
        name = f"{prefix}{k}"
        if is_list:
            for item in v:
                out += f"\n[[{name}]]\n" + to_toml(item, name + ".")
        else:
            out += f"\n[{name}]\n" + to_toml(v, name + ".")
    return out


HEADER = (
    "# GENERATED from ferro_art/scene/paper.py (the paper's Table 1 converted to SI; read its docstring).\n"
    "# Regenerate: python -m ferro_art.scene.paper\n"
)

if __name__ == "__main__":  # pragma: no cover
    from pathlib import Path

    out = Path(__file__).resolve().parents[2] / "presets" / "paper_table1.toml"
    out.write_text(HEADER + to_toml(paper_preset()))
    print(f"wrote {out}")
