"""Fixed controllers u = pi(x_hat): analytic laws (tables, MPC and NNs come later)."""

from .analytic import AnalyticController

__all__ = ["AnalyticController"]
