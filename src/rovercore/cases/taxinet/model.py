"""The taxiing loop itself: the steering law, the problem on a (p_x, theta) or (p_x, p_y,
theta) grid and the failure function, for a ``TaxiNetConfig`` (units: m, rad, s)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ...controllers import AnalyticController
from ...grid import Grid
from ...systems import taxiing_aircraft, taxiing_aircraft_2d

__all__ = ["taxi_law", "taxi_law_2d", "problem", "failure_fn"]


def taxi_law(xhat, p):
    """u = tan(clip(a p_x_hat + b theta_hat, +-phi_max)) (1/s per m/s: the heading rate over
    the speed) for the estimate (p_x m, p_y m, theta rad); p = (a rad/m, b, phi_max rad)."""
    return jnp.tan(jnp.clip(p[0] * xhat[0] + p[1] * xhat[2], -p[2], p[2]))


def taxi_law_2d(xhat, p):
    """The same law on the reduced estimate (p_x m, theta rad); p = (a rad/m, b, phi_max rad)."""
    return jnp.tan(jnp.clip(p[0] * xhat[0] + p[1] * xhat[1], -p[2], p[2]))


def problem(config, gains=None, grid_shape=None):
    """(dynamics, controller, grid, failure l on the grid (grid.shape, m), x0 in the grid's
    coordinates ((p_x, theta) or (p_x, p_y, theta), m and rad)).

    ``gains`` (a, b) and ``grid_shape`` (2 or 3 sizes) override the config's; ValueError for
    another number of sizes."""
    a, b = config.gains if gains is None else gains
    params = jnp.asarray([a, b, config.phi_max], jnp.float32)
    shape = tuple(config.grid if grid_shape is None else grid_shape)
    if len(shape) == 2:
        grid = Grid((config.lo[0], config.lo[2]), (config.hi[0], config.hi[2]), shape)
        dyn = taxiing_aircraft_2d(config.v)
        ctrl = AnalyticController(taxi_law_2d, monotone=True, params=params, name="tan(a px + b theta)")
        x0 = np.array([config.x0[0], config.x0[2]])
    elif len(shape) == 3:
        grid = Grid(config.lo, config.hi, shape)
        dyn = taxiing_aircraft(config.v)
        ctrl = AnalyticController(taxi_law, monotone=True, params=params, name="tan(a px + b theta)")
        x0 = np.asarray(config.x0, float)
    else:
        raise ValueError(f"grid must have 2 (p_x, theta) or 3 (p_x, p_y, theta) entries, got {shape}")
    failure = config.half_width - np.abs(grid.axes[0]).reshape((-1,) + (1,) * (grid.ndim - 1)) \
        * np.ones(grid.shape)
    return dyn, ctrl, grid, failure, x0


def failure_fn(config):
    """l(x) = half_width - |p_x| (m) for one state x (n,): negative off the runway."""
    hw = config.half_width
    return lambda x: hw - jnp.abs(x[0])
