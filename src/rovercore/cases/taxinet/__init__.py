"""The aircraft-taxiing case study (TaxiNet, paper section 6.1): the largest safe error
coverage, the error budget and a sweep of the controller's gains."""

from .case import TaxiNetConfig as TaxiNetConfig
from .case import coverage_sweep as coverage_sweep
from .case import coverage_unit as coverage_unit
from .case import design_sweep as design_sweep
from .case import design_trajectories as design_trajectories
from .case import design_unit as design_unit
from .case import design_units as design_units
from .case import error_box as error_box
from .case import failure_fn as failure_fn
from .case import largest_safe_coverage as largest_safe_coverage
from .case import load_errors as load_errors
from .case import max_safe_coverage as max_safe_coverage
from .case import problem as problem
from .case import quick as quick
from .case import run as run
from .case import synthetic_errors as synthetic_errors
from .case import taxi_law as taxi_law
from .case import taxi_law_2d as taxi_law_2d
from .case import value_at_x0_fn as value_at_x0_fn
from .case import verify_given_bound as verify_given_bound
from .result import OUTSIDE as OUTSIDE
from .result import CoverageStudy as CoverageStudy
from .result import TaxiNetResult as TaxiNetResult

__all__ = ["TaxiNetConfig", "TaxiNetResult", "CoverageStudy", "run", "quick", "problem", "failure_fn", "error_box",
           "value_at_x0_fn", "synthetic_errors", "load_errors", "max_safe_coverage", "verify_given_bound",
           "coverage_sweep", "largest_safe_coverage", "design_unit", "coverage_unit", "design_units",
           "design_sweep", "design_trajectories", "taxi_law", "taxi_law_2d", "OUTSIDE"]
