"""The HJ PDE solver. It knows nothing about controllers: it takes a Hamiltonian."""

from .hamiltonian import Hamiltonian, lax_friedrichs
from .solve import ACCURACY, SolverSettings, advance, solve, solve_values
from .upwind import SCHEMES

__all__ = ["Hamiltonian", "lax_friedrichs", "SolverSettings", "ACCURACY", "solve", "solve_values",
           "advance", "SCHEMES"]
