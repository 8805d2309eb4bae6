"""Fixed controllers u = pi(x_hat): analytic laws (tables, MPC and NNs come later)."""

from .analytic import AnalyticController
from .mlp import MLPController
from .tabulated import TabulatedController

__all__ = ["AnalyticController", "TabulatedController", "MLPController"]
