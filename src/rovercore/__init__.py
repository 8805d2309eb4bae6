"""rovercore: Hamilton-Jacobi verification of perception-based controllers."""

from importlib.metadata import PackageNotFoundError, version as _version

from . import bounds
from .bounds import ControlSet, control_set
from .controllers import AnalyticController, MLPController, TabulatedController
from .dynamics import ControlAffineDynamics
from .perception import BoxError, ErrorSamples, GrowingBoxError
from .grid import Grid
from .hj import Hamiltonian, SolverSettings, solve
from .value import ValueFunction
from .verification import Verification, load, max_safe_scale, verify

try:
    __version__ = _version("rovercore")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"

__all__ = ["Grid", "ControlAffineDynamics", "Hamiltonian", "SolverSettings", "solve", "ValueFunction",
           "BoxError", "GrowingBoxError", "ErrorSamples", "AnalyticController", "TabulatedController", "MLPController", "ControlSet", "control_set",
           "verify", "max_safe_scale", "load", "Verification", "bounds", "__version__"]
