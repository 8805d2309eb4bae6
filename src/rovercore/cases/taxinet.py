"""Aircraft taxiing with a TaxiNet-like perception error (paper section 6.1, REFERENCE 2.1).

State (p_x [m] crosstrack, p_y [m] downtrack, theta [rad] heading error), v = 5 m/s,
controller u = tan(a p_x_hat + b theta_hat) with a = -0.013, b = -0.44 (monotone in
each estimate, so the control set is exact: corner errors), failure |p_x| >= 10.

By default the solve is the exact 2-D reduction on (p_x, theta): nothing depends on
p_y, so V is constant along p_y (away from the p_y boundary of a 3-D grid).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import jax.numpy as jnp
import numpy as np

from ..closed_loop import closed_loop_hamiltonian
from ..controllers import AnalyticController
from ..errors import BoxError
from ..grid import Grid
from ..hj import solve
from ..systems import taxiing_aircraft, taxiing_aircraft_2d

__all__ = ["TaxiNetConfig", "run", "taxi_law", "taxi_law_2d", "problem"]


def taxi_law(xhat, gains):
    """u = tan(a p_x_hat + b theta_hat) for the 3-D state (p_x, p_y, theta)."""
    return jnp.tan(gains[0] * xhat[0] + gains[1] * xhat[2])


def taxi_law_2d(xhat, gains):
    """u = tan(a p_x_hat + b theta_hat) for the reduced state (p_x, theta)."""
    return jnp.tan(gains[0] * xhat[0] + gains[1] * xhat[1])


@dataclass(frozen=True)
class TaxiNetConfig:
    """The paper's taxiing setup (units: m, rad, s)."""

    v: float = 5.0
    gains: tuple[float, float] = (-0.013, -0.44)
    bound: tuple[float, float] = (1.0, 0.05)  # (e_px in m, e_theta in rad)
    x0: tuple[float, float, float] = (0.0, 100.0, 0.0)
    horizon: float = 20.0
    half_width: float = 10.0  # failure |p_x| >= half_width
    lo: tuple[float, float, float] = (-11.0, 100.0, -0.49)
    hi: tuple[float, float, float] = (11.0, 250.0, 0.49)
    grid: tuple[int, ...] = (101, 101)  # 2 entries: (p_x, theta) reduction; 3: full 3-D
    accuracy: str = "very_high"
    progress: bool = True


def problem(config: TaxiNetConfig):
    """(dynamics, controller, grid, failure l on the grid, x0 in the grid's coordinates)."""
    gains = jnp.asarray(config.gains, jnp.float32)
    if len(config.grid) == 2:
        grid = Grid((config.lo[0], config.lo[2]), (config.hi[0], config.hi[2]), config.grid)
        dyn = taxiing_aircraft_2d(config.v)
        ctrl = AnalyticController(taxi_law_2d, monotone=True, params=gains, name="tan(a px + b theta)")
        x0 = np.array([config.x0[0], config.x0[2]])
    elif len(config.grid) == 3:
        grid = Grid(config.lo, config.hi, config.grid)
        dyn = taxiing_aircraft(config.v)
        ctrl = AnalyticController(taxi_law, monotone=True, params=gains, name="tan(a px + b theta)")
        x0 = np.asarray(config.x0, float)
    else:
        raise ValueError(f"grid must have 2 (p_x, theta) or 3 (p_x, p_y, theta) entries, got {config.grid}")
    failure = config.half_width - np.abs(grid.axes[0]).reshape((-1,) + (1,) * (grid.ndim - 1)) \
        * np.ones(grid.shape)
    return dyn, ctrl, grid, failure, x0


def error_box(config: TaxiNetConfig, ndim: int) -> BoxError:
    e_px, e_th = config.bound
    return BoxError([e_px, e_th] if ndim == 2 else [e_px, 0.0, e_th])


def run(config: TaxiNetConfig = TaxiNetConfig()) -> dict:
    """Verify the taxiing closed loop at one error bound: V(x0) and the verdict."""
    t_start = time.perf_counter()
    dyn, ctrl, grid, failure, x0 = problem(config)
    error = error_box(config, grid.ndim)
    ham = closed_loop_hamiltonian(dyn, config.horizon, controller=ctrl, error=error, n=grid.ndim)
    vf = solve(ham, grid, failure, [0.0, -config.horizon], mode="brt", accuracy=config.accuracy,
               progress=config.progress)
    v_x0 = float(vf.at(x0))
    return {
        "x0": list(config.x0),
        "bound": list(config.bound),
        "gains": list(config.gains),
        "value_x0": v_x0,
        "safe": bool(v_x0 > 0),
        "exact": True,
        "grid": grid.describe(),
        "reduction": "2-D (p_x, theta): nothing depends on p_y" if grid.ndim == 2 else "full 3-D",
        "accuracy": config.accuracy,
        "scheme": vf.metadata["scheme"],
        "config": asdict(config),
        "timings": {"total_s": time.perf_counter() - t_start},
    }
