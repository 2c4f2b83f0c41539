"""Scene description: TOML presets validated into frozen records (SI units)."""
from .load import (
    Frozen,
    PresetError,
    count_fluid_particles,
    key_default,
    lattice_counts,
    load_preset,
    replace,
    section_defaults,
    with_changes,
)

__all__ = ["Frozen", "PresetError", "load_preset", "replace", "count_fluid_particles", "lattice_counts",
           "section_defaults", "key_default", "with_changes"]
