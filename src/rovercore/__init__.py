"""rovercore: Hamilton-Jacobi verification of perception-based controllers."""

from importlib.metadata import PackageNotFoundError, version as _version

from .dynamics import ControlAffineDynamics
from .grid import Grid
from .hj import Hamiltonian, SolverSettings, solve
from .value import ValueFunction

try:
    __version__ = _version("rovercore")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"

__all__ = ["Grid", "ControlAffineDynamics", "Hamiltonian", "SolverSettings", "solve", "ValueFunction",
           "__version__"]
