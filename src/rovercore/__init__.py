"""rovercore: Hamilton-Jacobi verification of perception-based controllers.

The public surface: every name below is re-exported from the module that defines it, and the
subpackages users reach for are attributes of the package. Layers, lowest first (see the docs'
architecture page): core (grid, dynamics, perception, hj, value, replay, ...), bounds and
controllers, verification and rollouts, falsify, the case studies, the command line.
"""

from importlib.metadata import PackageNotFoundError, version as _version

from . import bounds as bounds
from . import controllers as controllers
from . import dynamics as dynamics
from . import failure_sets as failure_sets
from . import falsify as falsify
from . import hj as hj
from . import parallel as parallel
from . import perception as perception
from . import refinement as refinement
from . import replay as replay
from . import rollout as rollout
from . import state_error as state_error
from . import systems as systems
from . import value as value
from . import verification as verification
from .bounds import ControlSet as ControlSet
from .bounds import control_set as control_set
from .bounds.range import RangeBounds as RangeBounds
from .controllers import AnalyticController as AnalyticController
from .controllers import Controller as Controller
from .controllers import MLPController as MLPController
from .controllers import NetworkBounds as NetworkBounds
from .controllers import TableBounds as TableBounds
from .controllers import TabulatedController as TabulatedController
from .dynamics import ControlAffineDynamics as ControlAffineDynamics
from .grid import Grid as Grid
from .hj import Hamiltonian as Hamiltonian
from .hj import SolverSettings as SolverSettings
from .hj import solve as solve
from .perception import BoxError as BoxError
from .perception import ErrorSamples as ErrorSamples
from .perception import GrowingBoxError as GrowingBoxError
from .refinement import Refinement as Refinement
from .refinement import refine as refine
from .state_error import GridError as GridError
from .state_error import RegionError as RegionError
from .state_error import StateDependentError as StateDependentError
from .value import ValueFunction as ValueFunction
from .verification import Verification as Verification
from .verification import load as load
from .verification import max_safe_scale as max_safe_scale
from .verification import verify as verify

try:
    __version__ = _version("rovercore")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"

__all__ = [
    # problem description
    "Grid", "ControlAffineDynamics", "BoxError", "GrowingBoxError", "ErrorSamples",
    # state-dependent error bounds ebar(x, t) of the true state
    "StateDependentError", "GridError", "RegionError",
    # controllers: the protocol, the three kinds, their bound settings and what a range bound returns
    "Controller", "AnalyticController", "TabulatedController", "MLPController", "NetworkBounds",
    "TableBounds", "RangeBounds",
    # control sets, verification, the solver
    "ControlSet", "control_set", "verify", "max_safe_scale", "load", "Verification",
    # three-valued verdicts by grid refinement
    "refine", "Refinement",
    "Hamiltonian", "SolverSettings", "solve", "ValueFunction",
    # subpackages and modules
    "bounds", "controllers", "dynamics", "failure_sets", "falsify", "hj", "parallel", "perception",
    "refinement", "replay", "rollout", "state_error", "systems", "value", "verification",
    "__version__",
]
