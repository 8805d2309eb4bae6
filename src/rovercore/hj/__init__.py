"""The HJ PDE solver. It knows nothing about controllers: it takes a Hamiltonian."""

from .hamiltonian import Hamiltonian as Hamiltonian
from .hamiltonian import lax_friedrichs as lax_friedrichs
from .solve import ACCURACY as ACCURACY
from .solve import SolverSettings as SolverSettings
from .solve import advance as advance
from .solve import solve as solve
from .solve import solve_values as solve_values
from .upwind import SCHEMES as SCHEMES

__all__ = ["Hamiltonian", "lax_friedrichs", "SolverSettings", "ACCURACY", "solve", "solve_values",
           "advance", "SCHEMES"]
