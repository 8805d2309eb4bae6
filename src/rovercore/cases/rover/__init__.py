"""The rover case study (paper section 6.2): an MPC expert, its NN imitation, their BRTs, Monte Carlo
and falsification baselines, counterexamples and the lights-on policy.

Stage modules: ``config`` (the problem and its settings), ``tables`` (the MPC table), ``policy``
(the NN), ``brts``, ``baselines`` (falsifiers and counterexamples), ``diagnostics`` (the solver
model), ``lights``, ``report`` (figures and files); ``case.run`` composes them. Importing the
package registers the numba Monte Carlo kernel (``mc_kernel``) with ``falsify.backends``.
"""

from . import mc_kernel as mc_kernel
from .case import RoverResult as RoverResult
from .case import run as run
from .config import GOAL as GOAL
from .config import OBSTACLES as OBSTACLES
from .config import OUTSIDE as OUTSIDE
from .config import STARTS as STARTS
from .config import RoverConfig as RoverConfig
from .config import RoverProblem as RoverProblem
from .config import failure as failure
from .config import problem as problem
from .config import quick as quick
from .lights import LightsPolicy as LightsPolicy
from .lights import lights_policy as lights_policy
from .lights import lights_unit as lights_unit
from .lights import simulate_lights as simulate_lights
from .missions import contacts as contacts
from .missions import goal_step as goal_step
from .missions import perfect_estimation_mission as perfect_estimation_mission
from .policy import nn_policy as nn_policy
from .tables import mpc_table as mpc_table

__all__ = ["RoverConfig", "RoverResult", "RoverProblem", "run", "quick", "problem", "mpc_table", "nn_policy",
           "failure", "GOAL", "OBSTACLES", "STARTS", "OUTSIDE", "LightsPolicy", "lights_policy", "lights_unit",
           "simulate_lights", "perfect_estimation_mission", "contacts", "goal_step"]
