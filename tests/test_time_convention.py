"""One time convention: in verify() the dynamics see the same forward time t in [0, T] as the
error bound (t = 0 at the start of the horizon), checked against a closed form."""

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc

A, T1, K, EB, C, T = 2.0, 0.5, 0.5, 0.2, 1.0, 2.0


def _drift(x, t):
    # a push of A during the first T1 s of the horizon only (forward time)
    return jnp.where(t < T1, A, 0.0) - x


def closed_form_edge() -> float:
    """x' = a(t) - x + u, u = -K (x + e), |e| <= EB, failure x >= C. The worst error
    e = -EB gives x' = a(t) + K EB - (1 + K) x; for x0 below (A + K EB) / (1 + K) the state
    rises until T1 and then decays to K EB / (1 + K) < C, so x0 fails iff x(T1) >= C."""
    lam, b = 1.0 + K, A + K * EB
    return (C - b / lam * (1.0 - np.exp(-lam * T1))) * np.exp(lam * T1)


def _problem():
    dyn = rc.ControlAffineDynamics(_drift, lambda x, t: jnp.eye(1), [-10.0], [10.0])
    ctrl = rc.AnalyticController(lambda xh: -K * xh[0], monotone=True, name="linear")
    grid = rc.Grid([-2.0], [3.0], [201])
    return dyn, ctrl, grid


@pytest.mark.parametrize("method", ["corners", "control_set"])
def test_early_drift_moves_the_brt_to_the_closed_form(method):
    dyn, ctrl, grid = _problem()
    ver = rc.verify(dyn, ctrl, rc.BoxError([EB]), grid, lambda s: C - s[0], T, method=method, progress=False)
    x = grid.axes[0]
    brt = np.asarray(ver.brt(0.0))
    edge = float(x[brt].min())
    # the BRT is {x >= edge} (one interval up to the grid's end)
    assert np.all(brt[x >= edge])
    ref = closed_form_edge()
    # reading the drift at solver times (t - T < 0 < T1) would push for the whole horizon and
    # put the edge below the grid's end
    assert abs(edge - ref) < 3 * grid.spacing[0], (edge, ref)


def test_late_start_sees_no_push():
    """V(x, t) at forward time t >= T1: the push is over, only the error's K EB / (1 + K) < C
    remains, so the BRT at t = 1 s is the failure set itself (x >= C)."""
    dyn, ctrl, grid = _problem()
    ver = rc.verify(dyn, ctrl, rc.BoxError([EB]), grid, lambda s: C - s[0], T, times=[0.0, 1.0], progress=False)
    x = grid.axes[0]
    edge = float(x[np.asarray(ver.brt(1.0))].min())
    assert abs(edge - C) < 2 * grid.spacing[0], edge
