"""The aircraft-taxiing case study (TaxiNet): the largest safe error coverage, the error
budget and a sweep of the controller's gains."""

from .case import (TaxiNetConfig, coverage_unit, design_sweep, design_trajectories, design_unit, design_units,
                   error_box, failure_fn, load_errors, max_safe_coverage, problem, quick, run, synthetic_errors,
                   taxi_law, taxi_law_2d, value_at_x0_fn)

__all__ = ["TaxiNetConfig", "run", "quick", "problem", "failure_fn", "error_box", "value_at_x0_fn",
           "synthetic_errors", "load_errors", "max_safe_coverage", "design_unit", "coverage_unit", "design_units",
           "design_sweep", "design_trajectories", "taxi_law", "taxi_law_2d"]
