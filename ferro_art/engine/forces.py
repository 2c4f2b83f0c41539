"""The non-pressure forces a scene needs, as named stages chosen (and imported) once per scene.

Each stage's ``apply()`` adds its acceleration to p.a and returns its own stats (a dict, or None
when it has none); Simulation.step keeps them by name in ``stage_stats``.
"""
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class ForceStage:
    name: str
    apply: Callable[[], dict | None]


def force_stages(sim, m) -> list[ForceStage]:
    """Viscosity, surface tension (one model), magnetics: only those the scene uses."""
    p, stages = sim.p, []
    if m.viscosity > 0:
        from .viscosity import add_viscosity

        stages.append(ForceStage("viscosity", lambda: add_viscosity(p, m.viscosity)))
    if m.surface_tension > 0 and m.surface_tension_model == "akinci2013":
        from .surface_tension import add_akinci_surface_tension, compute_normals

        def akinci():
            compute_normals(p)
            add_akinci_surface_tension(p, m.surface_tension)

        stages.append(ForceStage("surface_tension", akinci))
    elif m.surface_tension > 0 and m.surface_tension_model == "paper":
        from .surface_tension import add_paper_surface_tension

        stages.append(ForceStage("surface_tension", lambda: add_paper_surface_tension(p, m.surface_tension)))
    if sim.magnetics is not None:
        stages.append(ForceStage("magnetics", lambda: sim.magnetics.add_forces(sim.magnet_states())))
    return stages
