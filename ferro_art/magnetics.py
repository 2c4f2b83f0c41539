"""Magnetics, public face: external fields of magnets and the particle magnetization solve.

Re-exports :mod:`ferro_art.engine.magnets` (closed forms, SI) and
:mod:`ferro_art.engine.magnetization` (all-pairs dipole solve with demagnetization).
"""
from .engine.magnetization import (  # noqa: F401
    FLOPS_PER_PAIR,
    MagnetizationSolver,
    convergence_history,
    dense_interaction_matrix,
    dipole_sum_numpy,
    solve_dense,
    solve_magnetization,
)
from .engine.magnets import (  # noqa: F401
    MU0,
    MagnetSet,
    bar_field,
    coil_field,
    core_radius,
    dipole_field,
    dipole_field_gradient,
    external_field,
    external_field_gradient,
)
