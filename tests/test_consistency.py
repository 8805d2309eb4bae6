"""consistency.inclusion_reach: V-steered trajectories of the solver's own model.

x' = u on a line, failure {x <= 0}: with U = [-1, 0.5] the inclusion's best trajectory
runs down at speed 1, so its lowest l from x0 > 0 is x0 - T, which is also V(x0)
(closed form); a V lowered by hand is caught as "not reached by the solver's model".
"""

from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import consistency
from rovercore.bounds.control_set import ControlSet
from rovercore.falsify import Falsification
from rovercore.value import ValueFunction

T = 2.0


def _f0(x, t):
    return jnp.zeros(1, x.dtype)


def _G(x, t):
    return jnp.ones((1, 1), x.dtype)


def _failure(x):
    return x[0]


def _verify(lo_fn, hi_fn):
    grid = rc.Grid([-2.5], [4.0], [261])  # wide enough below 0 that no run leaves it
    dyn = rc.ControlAffineDynamics(_f0, _G, [-1.0], [1.0])
    x = grid.axes[0]
    cs = ControlSet(jnp.asarray(lo_fn(x), jnp.float32)[None, :, None], jnp.asarray(hi_fn(x), jnp.float32)[None, :, None],
                    jnp.zeros(1), exact=True, method="given")
    ver = rc.verify(dyn, None, rc.BoxError([0.0]), grid, _failure, T, control_set=cs, progress=False)
    return grid, ver


def test_inclusion_reaches_the_closed_form_minimum():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    x0 = np.linspace(0.3, 3.7, 35)[:, None]
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, x0[:, 0] - T, atol=1e-3)
    # and the PDE's V agrees with it (the solver's model and its value are consistent here)
    np.testing.assert_allclose(np.asarray(ver.at(x0)), x0[:, 0] - T, atol=0.03)


def test_a_box_that_forbids_descending_stops_the_inclusion():
    # above x = 1.5 the box is [0, 1]: nothing can move down, so l stays at x0 there
    grid, ver = _verify(lambda x: np.where(x < 1.5, -1.0, 0.0), lambda x: np.ones_like(x))
    x0 = np.array([[1.0], [2.0], [3.0]])
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, [1.0 - T, 2.0, 3.0], atol=1e-3)


def test_a_value_lower_than_its_model_is_attributed_to_the_solution():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    vf = ver.value
    low = replace(ver, value=ValueFunction(np.asarray(vf.values) - 1.0, vf.times, vf.grid, vf.metadata))
    x0 = np.linspace(0.25, 3.75, 15)[:, None]  # BRT of the lowered V: x0 < 3
    none = Falsification(x0, np.full(len(x0), np.inf, np.float32), np.zeros((0,)), "none")
    rep = consistency.gap_attribution(low, none, consistency.inclusion_reach(low, x0, progress=False))
    in_brt = x0[:, 0] < 3.0
    reach = x0[:, 0] < T
    assert rep["brt_not_falsified"] == in_brt.sum() == 11
    assert rep["reached_by_solver_model"] == (in_brt & reach).sum() == 7
    assert rep["not_reached_by_solver_model"] == (in_brt & ~reach).sum() == 4
    assert rep["solver_model_reaches_outside_brt"] == 0


def test_refusals():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    with pytest.raises(ValueError, match="control set"):
        consistency.inclusion_reach(replace(ver, control_set=None), np.ones((2, 1)), progress=False)
    with pytest.raises(ValueError, match="dynamics"):
        consistency.inclusion_reach(replace(ver, problem={}), np.ones((2, 1)), failure=_failure, progress=False)
    with pytest.raises(ValueError, match=r"shape \(B, 1\)"):
        consistency.inclusion_reach(ver, np.ones((2, 3)), progress=False)
    none = Falsification(np.ones((2, 1)), np.ones(2), np.zeros((0,)), "none")
    with pytest.raises(ValueError, match="one per state"):
        consistency.gap_attribution(ver, none, np.ones(3))
